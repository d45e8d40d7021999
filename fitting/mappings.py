"""Unconstrained latent <-> physical value: the parameterisation of every fitted parameter.

- ``sigmoid`` (default): ``p = lo + (hi - lo) / (1 + exp(-x))``. Every latent
  value is legal, so the optimiser never leaves the range and no clamp is
  sprinkled after a step; the price is a vanishing slope near the bounds,
  which Adam's per-variable normalisation largely absorbs.
- ``clamp``: ``p = x``, projected back into ``[lo, hi]`` after each step
  (projected gradient descent). The default for parameters seen only up to an
  offset (a height: its [0, 1] range is a convention, and a sigmoid would slow
  the relief's tops and bottoms; measured on bumpmap.png at 256², 60 s: RMSE
  0.069 with clamp against 0.081 with sigmoid at twice the rate).

``forward`` works on numpy arrays and on Dr.Jit arrays alike (the fit maps its
Dr.Jit latents inside the differentiable step, so the chain rule is Dr.Jit's);
``inverse`` (numpy) sets a latent from a physical start value.
"""
from __future__ import annotations

import numpy as np


def _is_drjit(x) -> bool:
    return type(x).__module__.startswith("drjit")


class Mapping:
    name = "base"

    def __init__(self, lo: float, hi: float):
        if not hi > lo:
            raise ValueError(f"a parameter range needs lo < hi, got [{lo}, {hi}]")
        self.lo, self.hi = float(lo), float(hi)

    def forward(self, x):
        raise NotImplementedError

    def inverse(self, p) -> np.ndarray:
        raise NotImplementedError

    def project(self, x):
        """Bring a latent back into its legal set after a step (identity for sigmoid)."""
        return x


class SigmoidMapping(Mapping):
    name = "sigmoid"
    #: Values at the bounds are taken this fraction of the span inside (the sigmoid reaches them only at infinity).
    margin = 1e-4

    def forward(self, x):
        if _is_drjit(x):
            import drjit as dr

            return self.lo + (self.hi - self.lo) * 0.5 * (1.0 + dr.tanh(0.5 * x))
        x = np.asarray(x, np.float64)
        return self.lo + (self.hi - self.lo) * 0.5 * (1.0 + np.tanh(0.5 * x))  # stable logistic

    def inverse(self, p):
        t = (np.asarray(p, np.float64) - self.lo) / (self.hi - self.lo)
        t = np.clip(t, self.margin, 1.0 - self.margin)
        return np.log(t) - np.log1p(-t)


class ClampMapping(Mapping):
    name = "clamp"

    def forward(self, x):
        # The latent is kept inside the range by ``project``, so the map is the identity (a clip here would
        # zero the gradient of a texel sitting on a bound, which could then never leave it).
        return x if _is_drjit(x) else np.asarray(x, np.float64)

    def inverse(self, p):
        return np.clip(np.asarray(p, np.float64), self.lo, self.hi)

    def project(self, x):
        if _is_drjit(x):
            import drjit as dr

            return dr.clip(x, self.lo, self.hi)
        return np.clip(x, self.lo, self.hi)


MAPPINGS = {"sigmoid": SigmoidMapping, "clamp": ClampMapping}


def make_mapping(name: str, lo: float, hi: float) -> Mapping:
    return MAPPINGS[name](lo, hi)


__all__ = ["Mapping", "SigmoidMapping", "ClampMapping", "MAPPINGS", "make_mapping"]
