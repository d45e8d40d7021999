"""The values being optimised: one Dr.Jit latent per fitted parameter, Adam's state, and iterate averages.

Everything here stays a Dr.Jit array between steps (no host round trip on the
hot path): the latents are ``drjit.opt.Adam`` parameters, the physical value
is the mapping of the latent taken inside the differentiable step, and the
averaged iterate is folded in with Dr.Jit arithmetic. Learning rates are
opaque Dr.Jit scalars, so a changing schedule does not recompile the kernels.

Checkpoints go through ``to_arrays``/``load_arrays`` (numpy), which carry
every latent, its average and Adam's moments and step counts.
"""
from __future__ import annotations

import numpy as np

import drjit as dr
import mitsuba as mi

from .params import FittedParam
from .resample import resize

#: Adam's denominator offset: losses are means over pixels, so per-texel gradients are tiny (1e-7 is common),
#: and Dr.Jit's Adam adds epsilon² under the square root.
ADAM_EPSILON = 1e-12


def project_state(adam, key: str, mapping):
    """Bring ``adam``'s parameter ``key`` back into ``mapping``'s legal set after a step, keeping its moments
    (a sigmoid latent needs nothing)."""
    if mapping.name == "sigmoid":
        return
    value, promoted, lr, extra = adam.state[key]
    projected = mi.TensorXf(mapping.project(dr.detach(value)))
    dr.enable_grad(projected)
    adam.state[key] = (projected, promoted, lr, extra)


class Latents:
    """Latents, their Adam state and averages, keyed by scene key; see the module docstring."""

    def __init__(self, fitted: list[FittedParam], beta1: float, beta2: float):
        self.fitted = {fp.key: fp for fp in fitted}
        self.adam = dr.opt.Adam(lr=0.0, beta_1=beta1, beta_2=beta2, epsilon=ADAM_EPSILON)
        self.levels = {fp.key: 0 for fp in fitted}
        #: Steps taken at the current level (the average's warm-up), and the running average (None: none yet).
        self.level_steps = {fp.key: 0 for fp in fitted}
        self.averages: dict = {fp.key: None for fp in fitted}
        #: The running mean of the squared latents, beside the average: the iterates' spread around it.
        self.squares: dict = {}

    # -------------------------------------------------------------- values
    def set_physical(self, fp: FittedParam, physical: np.ndarray, level: int):
        """Start ``fp`` at ``level`` from a physical numpy array (Adam's state for it is reset)."""
        self.levels[fp.key] = level
        self.set_latent(fp.key, fp.mapping.inverse(physical))
        self.averages[fp.key] = None
        self.squares.pop(fp.key, None)
        self.level_steps[fp.key] = 0

    def set_latent(self, key: str, latent: np.ndarray):
        latent = np.ascontiguousarray(latent, np.float32)
        if key in self.adam:
            del self.adam[key]  # a new value (and maybe shape): no momentum carried from the old one
        self.adam[key] = mi.TensorXf(latent)

    def latent(self, key: str):
        return self.adam[key]

    def physical(self, key: str):
        """The value the next step renders with, as a Dr.Jit tensor attached to the latent's AD graph."""
        return self.fitted[key].mapping.forward(self.adam[key])

    def estimate(self, key: str) -> np.ndarray:
        """The fit's answer (numpy, physical): the averaged iterate where there is one, else the current."""
        fp = self.fitted[key]
        latent = self.averages[key] if self.averages[key] is not None else dr.detach(self.adam[key])
        return fp.mapping.forward(np.asarray(latent.numpy(), np.float64)).reshape(fp.shape_at(self.levels[key]))

    def all_finite_gradients(self) -> bool:
        """Whether every latent's gradient is finite (one reduction and one read per step)."""
        ok = mi.Bool(True)
        for key in self.adam.keys():
            ok &= dr.all(dr.isfinite(dr.grad(self.adam[key]).array))
        return bool(ok[0] if hasattr(ok, "__getitem__") else ok)

    def clear_gradients(self):
        for key in list(self.adam.keys()):
            dr.clear_grad(self.adam[key])

    # -------------------------------------------------------------- stepping
    def step(self, rates: dict):
        """One Adam step with a rate per key (opaque scalars), then the mapping's projection."""
        for key, rate in rates.items():
            # An opaque scalar is a kernel input, not a literal baked into the kernel: no recompilation.
            self.adam.set_learning_rate({key: dr.opaque(mi.Float, float(rate))})
        self.adam.step()
        for key, fp in self.fitted.items():
            project_state(self.adam, key, fp.mapping)

    def fold_average(self, decay: float):
        """Fold the current latents into their running averages (the decay ramps up from 0 at a level's start:
        the first iterates of a level are noisy, and an average of few of them must not lag)."""
        for key in self.fitted:
            self.level_steps[key] += 1
            if decay <= 0:
                self.averages[key] = None
                continue
            n = self.level_steps[key]
            d = min(decay, (n - 1) / (n + 4))
            current = dr.detach(self.adam[key])
            avg = self.averages[key]
            square = self.squares.get(key)
            self.averages[key] = mi.TensorXf(current) if avg is None else d * avg + (1 - d) * current
            self.squares[key] = current * current if avg is None or square is None else \
                d * square + (1 - d) * current * current
        dr.schedule(self.averages, self.squares)

    def iterate_spread(self, key: str) -> np.ndarray | None:
        """The standard deviation of the recent iterates around their average, in physical units (None: no
        average yet); the answer (the average) still wanders by a fraction of it (fitting/uncertainty.py)."""
        avg, square = self.averages.get(key), self.squares.get(key)
        if avg is None or square is None:
            return None
        fp = self.fitted[key]
        a = np.asarray(avg.numpy(), np.float64)
        var = np.maximum(np.asarray(square.numpy(), np.float64) - a * a, 0.0)
        h = 1e-4  # the mapping's slope at the average, by central differences (numpy)
        slope = np.abs(fp.mapping.forward(a + h) - fp.mapping.forward(a - h)) / (2 * h)
        return (np.sqrt(var) * slope).reshape(fp.shape_at(self.levels[key]))

    def set_level(self, fp: FittedParam, level: int):
        """Move a map to ladder ``level``: latent and average upsampled bilinearly, within the map's UV islands
        where it has several (a rare host round trip); Adam's moments are reset (measured: better than
        carrying them over, docs/fitting.md)."""
        key = fp.key
        if fp.kind != "map" or level == self.levels[key]:
            return
        shape = fp.shape_at(level)
        resample = resize if fp.islands is None else fp.islands.resize
        latent = resample(np.asarray(dr.detach(self.adam[key]).numpy(), np.float64), shape[:2])
        avg = self.averages[key]
        self.levels[key] = level
        self.set_latent(key, latent)
        self.squares.pop(key, None)  # the spread is measured afresh at the new level
        # The average carries over: the answer stays smooth across the switch, where the new level's first
        # noisy steps would otherwise be all there is to report.
        self.averages[key] = None if avg is None else mi.TensorXf(
            np.ascontiguousarray(resample(np.asarray(avg.numpy(), np.float64), shape[:2]), np.float32))

    # -------------------------------------------------------------- checkpoints
    def to_arrays(self) -> dict:
        """numpy arrays of the whole state, by ``<field>::<key>`` (see ``load_arrays``)."""
        arrays = {}
        for key in self.fitted:
            value, _, _, (t, m, v, _) = self.adam.state[key]
            arrays[f"latent::{key}"] = np.asarray(dr.detach(value).numpy(), np.float32)
            arrays[f"adam_m::{key}"] = np.asarray(m.numpy(), np.float32)
            arrays[f"adam_v::{key}"] = np.asarray(v.numpy(), np.float32)
            arrays[f"adam_t::{key}"] = np.asarray(t.numpy(), np.uint32).reshape(-1)[:1]
            if self.averages[key] is not None:
                arrays[f"average::{key}"] = np.asarray(self.averages[key].numpy(), np.float32)
            if self.squares.get(key) is not None:
                arrays[f"square::{key}"] = np.asarray(self.squares[key].numpy(), np.float32)
        return arrays

    def load_arrays(self, arrays: dict, levels: dict, level_steps: dict):
        """Restore what ``to_arrays`` wrote; shapes are checked by the caller (``FitState.load``)."""
        for key, fp in self.fitted.items():
            self.levels[key] = int(levels[key])
            self.level_steps[key] = int(level_steps[key])
            self.set_latent(key, arrays[f"latent::{key}"])
            value, promoted, lr, (_, _, _, vmax) = self.adam.state[key]
            m = mi.Float(np.ravel(arrays[f"adam_m::{key}"]))
            v = mi.Float(np.ravel(arrays[f"adam_v::{key}"]))
            t = mi.UInt32(np.asarray(arrays[f"adam_t::{key}"], np.uint32).ravel()[:1])
            self.adam.state[key] = (value, promoted, lr, (t, m, v, vmax))
            avg = arrays.get(f"average::{key}")
            self.averages[key] = None if avg is None else mi.TensorXf(np.ascontiguousarray(avg, np.float32))
            square = arrays.get(f"square::{key}")
            if square is None:
                self.squares.pop(key, None)
            else:
                self.squares[key] = mi.TensorXf(np.ascontiguousarray(square, np.float32))

    def snapshot(self) -> dict:
        """The current answers' latents (Dr.Jit arrays are values: a reference is a snapshot)."""
        return {key: (self.averages[key] if self.averages[key] is not None else dr.detach(self.adam[key]))
                for key in self.fitted}

    def restore(self, snapshot: dict):
        """Go back to a ``snapshot`` (the best state, after a divergence): latents and answers alike."""
        for key, latent in snapshot.items():
            if tuple(latent.shape) != tuple(self.adam[key].shape):
                continue  # taken at another ladder level: keep the current one
            self.set_latent(key, np.asarray(latent.numpy(), np.float32))
            self.averages[key] = None
            self.squares.pop(key, None)


__all__ = ["Latents", "ADAM_EPSILON"]
