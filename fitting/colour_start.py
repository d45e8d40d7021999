"""A start for the colour parameters from the targets: a few majorise-minimise steps of the least squares in them.

Why: in a joint fit the base colour starts far from the truth (grey 0.5), and while it is wrong its error
dominates every pixel's residual; Adam normalises each parameter's gradient, so roughness and metallic move at
their full rate in whatever direction absorbs a little of the colour's error. Measured on TwoSidedPlane (a
dielectric of roughness 0.31, 250 steps at 40 s): from grey, roughness rose from the first step and the fit
ended a metal of roughness about 0.8 (roughness RMSE 0.46, metallic 0.81); started as a dielectric, roughness
rose the same way (0.52); with the base colour started at the truth and metallic and roughness at 0.5, it
converged (roughness 0.030, metallic 0.036). The colour's error, not metallic's start, chose the basin.

The method: with the other parameters at their start, a render is affine in a reflectance-like colour ``c``
(diffuse ``(1 - m) c``, Schlick's ``F0 = lerp(0.04, c, m)``; exactly so for one bounce, nearly for two), with a
Jacobian ``J >= 0`` (more reflectance never darkens a pixel). For ``f(c) = |I(c) - T|² / 2`` the diagonal
``D = diag(Jᵀ J 1)`` majorises ``Jᵀ J`` (``D - JᵀJ`` is diagonally dominant), so the step
``c <- clip(c - Jᵀ r / D)`` never increases ``f`` (a majorise-minimise step; clipping to the box keeps that).
``J 1`` is one forward-mode render per view, ``Jᵀ J 1`` and ``Jᵀ r`` one backward pass each; ``J`` does not
depend on ``c``, so ``D`` is computed once. Texels no pixel sees (``D = 0``) keep their start. ``STEPS`` steps
get most of the way for the well-seen texels (each step takes at least the share ``1 / n_max`` of the
remaining error, where ``n_max`` is the most texels one pixel blends: four for bilinear lookups). A texel few
pixels see has a small, noisy ``D``; a damping of a tenth of the median texel's keeps its step short.

What it is not: the answer. Metallic and roughness are at their start, so the colour is the best one *given*
them; the fit then moves all of them together. A parameter named in ``fit.init`` keeps that start, and
``fit.colour_start = false`` turns this off. Its time is charged to the fit's budget (it replaces steps).
"""
from __future__ import annotations

import gc
import time

import numpy as np

import drjit as dr
import mitsuba as mi

from .forward import ForwardModeRefused, tangent_image

#: Majorise-minimise steps (one backward pass per fitted view each, after the one-off ``D``).
STEPS = 2
#: Samples per pixel of its renders, at least (a noisy ``D`` or gradient would scatter the start).
MIN_SPP = 8


def colour_params(problem) -> list:
    """The fitted colour parameters (declared ``color``, a range starting at 0) the user gave no start for."""
    init = problem.config.fit.init
    return [fp for fp in problem.fitted
            if fp.color and fp.mapping.lo == 0.0 and fp.name not in init and fp.key not in init]


def _adjoint_of(problem, values, keys, sensor, spp, seed, adjoint) -> dict:
    """``Jᵀ adjoint`` for the parameters ``keys`` at ``values``: one render and its backward pass."""
    leaves = problem.put_physical(values, track=keys)
    image = mi.render(problem.scene, problem.params, sensor=sensor, spp=spp, seed=seed, seed_grad=seed + 1)
    dr.backward(dr.sum((image * adjoint).array))
    return {key: np.asarray(dr.grad(leaf).numpy(), np.float64).reshape(np.shape(values[key]))
            for key, leaf in leaves.items()}


def _tangent_of(problem, values, keys, sensor, spp, seed) -> np.ndarray:
    """``J 1``: the image's derivative when every texel of the parameters ``keys`` grows by one (forward mode)."""
    leaves = problem.put_physical(values, track=keys)
    return tangent_image(problem, [(leaf, dr.full(mi.TensorXf, 1.0, leaf.shape)) for leaf in leaves.values()],
                         sensor, spp, seed)


def colour_start(problem, start: dict, spp: int, seed: int = 0, steps: int = STEPS) -> tuple[dict, dict]:
    """(new starts {key: physical array} for the colour parameters, a record {"seconds", "loss", "params"}) from
    ``start`` {key: physical array} of every fitted parameter; ({}, {}) when there is nothing to do. ``loss``:
    the fitted views' mean half squared residual before each step, at ``spp`` (render noise included).

    Where Dr.Jit refuses the forward-mode render (``fitting.forward.ForwardModeRefused``), the start is skipped:
    ({}, a record with ``"skipped"``, the reason), the scene back at ``start``, and the fit goes on from its
    ordinary start."""
    keys = [fp.key for fp in colour_params(problem)]
    if not keys or not problem.sensors:
        return {}, {}
    t0 = time.perf_counter()
    try:
        return _colour_start(problem, keys, start, spp, seed, steps, t0)
    except ForwardModeRefused as refused:
        problem.put_physical(start)
        names = [fp.name for fp in problem.fitted if fp.key in keys]
        return {}, {"seconds": time.perf_counter() - t0, "params": names,
                    "skipped": f"the colour start was skipped: {refused}; the colour maps start from their "
                               "ordinary start"}


def _colour_start(problem, keys, start, spp, seed, steps, t0):
    # An earlier fit's scene, garbage but not yet collected, made these renders fail ("dr.while_loop():
    # encountered an exception", every joint case of a corpus run that followed another fit in its process:
    # ``fitting.forward``'s refusal, the tutorial loop's scene still held its gradient-tracking maps); collected
    # first.
    gc.collect()
    spp = max(MIN_SPP, int(spp))
    base = (int(seed) * 1_000_003) % (2 ** 30)  # the fit's seed moves every render's
    fitted = {fp.key: fp for fp in problem.fitted}
    values = {key: np.array(value, np.float64) for key, value in start.items()}
    majoriser = {key: np.zeros(np.shape(values[key])) for key in keys}
    for v, sensor in enumerate(problem.sensors):
        s = base + 20_011 + 97 * v
        tangent = _tangent_of(problem, values, keys, sensor, spp, s)
        grads = _adjoint_of(problem, values, keys, sensor, spp, s + 2, mi.TensorXf(tangent.astype(np.float32)))
        for key in keys:
            majoriser[key] += np.maximum(grads[key], 0.0)
    # A texel few pixels see has a small, noisy D: damped by a tenth of the typical texel's (Levenberg's
    # idea), its step stays short instead of jumping to the end of the range on one noisy gradient.
    damping = {key: 0.1 * float(np.median(d[d > 0])) if np.any(d > 0) else 0.0 for key, d in majoriser.items()}
    losses = []
    for k in range(steps):
        problem.put_physical(values)
        gradient = {key: np.zeros(np.shape(values[key])) for key in keys}
        loss = 0.0
        for v, sensor in enumerate(problem.sensors):
            s = base + 30_011 + 97 * v + 7 * k
            # The residual's own render and the backward pass use independent seeds (an unbiased J^T r).
            image = problem.render(sensor, spp, s)
            residual = image - np.asarray(problem.target_tensors[v].numpy(), np.float64).reshape(image.shape)
            loss += 0.5 * float(np.sum(residual ** 2))
            grads = _adjoint_of(problem, values, keys, sensor, spp, s + 3, mi.TensorXf(residual.astype(np.float32)))
            for key in keys:
                gradient[key] += grads[key]
        losses.append(loss / max(len(problem.sensors), 1))
        for key in keys:
            fp = fitted[key]
            seen = majoriser[key] > 0
            step = np.where(seen, gradient[key] / (majoriser[key] + damping[key]), 0.0)
            values[key] = np.clip(values[key] - step, fp.mapping.lo, fp.mapping.hi)
    problem.put_physical(start)
    return {key: values[key] for key in keys}, {"seconds": time.perf_counter() - t0, "loss": losses,
                                                "params": [fitted[key].name for key in keys]}


__all__ = ["colour_start", "colour_params", "STEPS"]
