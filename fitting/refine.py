"""Refitting a model of few degrees of freedom (constants per region, one constant) on the views themselves.

A region model or a constant built from the fitted map inherits the map's bias: a map of thousands of texels
is still far from converged where each texel gets little gradient (measured: the 6-region metallic truth of
the ``piecewise`` corpus case, 0 or 1 per region, read 0.07-0.10 and 0.80-0.86 off a 30-s map fit). With a
handful of values, each gathering the gradient of many pixels, a short optimisation on the fitted views
converges where the map did not. ``refit`` runs it for every map whose chosen model has few degrees of
freedom, all together (their renders interact), the others held at their chosen answers. Its steps are the fit's
own per-view body (``fitting.step.ViewLoss``), frozen like the fit's: only the latents' path into the scene
differs.

The region values are latents of the parameter's own mapping; the texture the renderer sees is gathered
from them per texel (``dr.gather``: its adjoint adds each texel's gradient into its region). Adam from
``drjit.opt``, the fit's constant learning rate decayed along a cosine, one view per step in turn at the judge's
samples per pixel (``fitting.select``: at the fit's own 4 spp, a refit started at the truth of a two-region
sphere wandered 0.04 off it; at 16 spp, 0.007); the answer is the mean of the second half's iterates.
"""
from __future__ import annotations

import math

import numpy as np

import drjit as dr
import mitsuba as mi

from .latents import ADAM_EPSILON, project_state
from .regions import region_values
from .step import ViewLoss, step_seeds

#: Steps of the refit (each step one view). 64 left `piecewise`'s roughness regions 0.047 off where they started from
#: a map that had walked (120 s, 2440 steps); 256 brought them to 0.004 on the very same estimates, and WaterBottle's
#: metallic regions from 0.038 to 0.031, for about 30-50 s more analysis at that scale (docs/fitting.md).
STEPS = 256
#: The rate at the last step, as a share of the first.
FINAL_RATE = 0.05
#: The samples per pixel of the first half's steps, as a share of the judge's (read at each refit, so that a
#: reanalysis can change it). The answer is the mean of the second half's iterates, which run at the judge's
#: samples. Measured at 0.25 on WaterBottle: the refit 15-28 % faster (a step's cost is mostly fixed) and its answers
#: worse, metallic regions 0.028 -> 0.070 off under ``helipad`` (docs/fitting.md, "Where the analysis's time goes").
EARLY_SPP_SHARE = 1.0


def _layout(candidate):
    """(values (R, C) numpy physical, texel index (h * w * C) into the flattened values, shape (h, w, C));
    a region model's unlabelled texels (gutters) share one extra row."""
    answer = np.asarray(candidate.answer, np.float64)
    shape = answer.shape
    channels = shape[-1]
    if candidate.model == "constant":
        labels, count = np.zeros(shape[:2], np.int64), 1
    else:
        partition = candidate.regions.partition
        labels = np.where(partition.labels >= 0, partition.labels, partition.count)
        count = partition.count + 1
    values = region_values(labels, answer, count)
    index = (labels.reshape(-1, 1) * channels + np.arange(channels)).ravel()
    return values, index.astype(np.uint32), shape


def refit(problem, chosen: dict, loss_fn, spp: int, seed: int, lr: float, steps: int | None = None,
          frozen: bool = True) -> dict:
    """{key: physical answer} refitted for every candidate in ``chosen`` {key: Candidate} of model "regions" or
    "constant" on a map; the other keys keep their answers. Returns only the refitted keys. ``steps``: default
    ``STEPS``, read at the call (an ablation may change it). ``frozen``: the steps' render and backward pass
    recorded once and replayed (``fitting.step.ViewLoss``, as the fit's own)."""
    steps = STEPS if steps is None else int(steps)
    fitted = {fp.key: fp for fp in problem.fitted}
    targets = [k for k, c in chosen.items() if c.model in ("regions", "constant") and fitted[k].kind == "map"]
    if not targets or not problem.sensors:
        return {}
    layouts = {key: _layout(chosen[key]) for key in targets}
    problem.put_physical({k: c.answer for k, c in chosen.items() if k not in targets})
    adam = dr.opt.Adam(lr=lr, epsilon=ADAM_EPSILON)
    for key in targets:
        values, _, _ = layouts[key]
        adam[key] = mi.TensorXf(np.ascontiguousarray(fitted[key].mapping.inverse(values), np.float32))
    indices = {key: mi.UInt32(layouts[key][1]) for key in targets}
    widths = {key: layouts[key][2][1] for key in targets}

    def textures(latents: dict) -> dict:
        """The region values gathered into each texel (``dr.gather``: its adjoint adds a texel's gradient into
        its region)."""
        out = {}
        for key, latent in latents.items():
            physical = fitted[key].mapping.forward(latent)
            texture = mi.TensorXf(dr.gather(mi.Float, physical.array, indices[key]), layouts[key][2])
            out[key] = fitted[key].scene_value(texture)
        return out

    # Frozen, a step replays one recording (a traced step's Python tracing was most of a small refit's time:
    # 64 steps, 2.7 s of a tiny fit's 3.6 s).
    view_loss = ViewLoss(problem, loss_fn, spp, frozen=frozen, scene_values=textures)
    early_spp = max(1, int(round(spp * EARLY_SPP_SHARE)))
    early_loss = view_loss if early_spp == spp else ViewLoss(problem, loss_fn, early_spp, frozen=frozen,
                                                             scene_values=textures)
    weight = dr.opaque(mi.Float, 1.0)
    count = len(problem.sensors)
    averages = {key: None for key in targets}
    try:
        for step in range(steps):
            view = step % count
            # Cosine decay to ``FINAL_RATE`` of the rate: one view per step is a noisy gradient, and a constant
            # rate leaves the values wandering by about one step's size (measured: a refit at a constant rate
            # ended above the map's loss on a two-region sphere).
            rate = lr * (FINAL_RATE + (1 - FINAL_RATE) * 0.5 * (1 + math.cos(math.pi * step / max(steps - 1, 1))))
            adam.set_learning_rate({key: dr.opaque(mi.Float, rate) for key in targets})
            latents = {key: adam[key] for key in targets}
            body = early_loss if step < steps // 2 else view_loss
            _, grads = body.function(problem.scene, latents, widths, problem.target_tensors[view],
                                     problem.sensors[view],
                                     dr.opaque(mi.UInt32, step_seeds(seed + 7919, step, view)), weight)
            for key in targets:
                dr.set_grad(latents[key], grads[key])
            adam.step()
            for key in targets:
                project_state(adam, key, fitted[key].mapping)
            if step >= steps // 2:  # the answer is the mean of the second half's iterates
                n = step - steps // 2 + 1
                for key in targets:
                    latent = np.asarray(dr.detach(adam[key]).numpy(), np.float64)
                    averages[key] = latent if averages[key] is None else averages[key] + (latent - averages[key]) / n
    finally:
        view_loss.release()  # outside any frozen call (fitting/step.py); twice on one body is harmless
        early_loss.release()
    out = {}
    for key in targets:
        values, index, shape = layouts[key]
        physical = fitted[key].mapping.forward(averages[key])
        out[key] = physical.reshape(values.shape).ravel()[index.astype(np.int64)].reshape(shape)
    return out


__all__ = ["refit", "STEPS"]
