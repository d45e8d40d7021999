"""A Gauss-Newton polish of the fitted constants after the last step, kept where the views prefer it.

Adam steps each value by its own gradient's sign and size. Where two fitted constants trade (a gold sphere's
metallic and roughness: less metal and a sharper lobe render alike), the loss is a long shallow valley, and
a fit stopped by its budget sits somewhere along it, far from the data's optimum, while each value's own
curvature is large: the uncertainty's distance term, a diagonal Gauss-Newton step (each value given the others
where they stand), reads it as converged. Measured (docs/fitting.md, "A Gauss-Newton polish of the constants"):
the sphere of ``tests/fitting/fit_fixtures.sphere_scene`` after 400 steps at metallic 0.928 and roughness 0.265
(the truth 1 and 0.3), the metallic's sigma 0.013.

For a handful of constants the whole Gauss-Newton step is cheap and exact in its directions: per fitted view,
one forward-mode tangent image per channel (``fitting.forward``), two independent renders of each, whose
products give the normal matrix ``J^T J`` without their noise's bias, each with its own render of the residual for
``J^T r``. The step solves the normal equations with the range's ends as bounds (a channel that would leave its
range is held on its end and the others solve again: the metal's 1 is where gold sits), and the judge of the model
selection (``fitting.select.HeldOutJudge``: every view, the held-out ones too, at common random numbers) keeps it
where the loss is no larger, else half of it, else nothing. Up to ``POLISH_STEPS`` steps.

What the step's own noise leaves: the two halves of ``J^T r`` (each tangent render with its residual) differ by
noise only, so their difference over tiles of pixels estimates the covariance of their mean, which the step
carries as ``H^-1 (that) H^-1``; the last step's diagonal goes into the constant's sigma as a distance from the
optimum (``Polish.step_variance``, ``fitting.uncertainty.texel_uncertainty``). A map is not
polished (its normal matrix would have a row per texel); nor is anything where Dr.Jit refuses a forward-mode
render (``ForwardModeRefused``: the record says so).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import mitsuba as mi

from .forward import ForwardModeRefused
from .select import TILE, HeldOutJudge, fitted_degrees_of_freedom
from .uncertainty import _leaves, _tangent_pair, tile_sums, whole_direction

#: Gauss-Newton steps at most, each judged (on fifteen gold-sphere fits of 60 to 400 Adam steps the judge took 0 to 3,
#: all three on three of them: ``benchmarks/polish_constants.py``).
POLISH_STEPS = 3
#: The tangent images have this many times the judge's samples per pixel (the residual's renders have the judge's):
#: their noise times the residual is most of the step's noise (measured on the gold sphere at 60 steps, six seeds of
#: one step: its spread 0.030 / 0.019 at 1x, 0.015 / 0.008 at 4x; the residual's samples x4 changed it by 10 % or less).
TANGENT_SPP_FACTOR = 4


@dataclass
class Polish:
    """What the polish did: the answers it leaves and, per polished key, the variance its last step's noise leaves in
    each channel (physical units squared), and the report's record per parameter name (``distance_sigma`` its square
    root); ``warning``: the line for the report's warnings where the constants could not be polished."""

    answers: dict
    step_variance: dict = field(default_factory=dict)
    record: dict = field(default_factory=dict)
    warning: str | None = None


def polished_keys(problem) -> list:
    """The fitted constants, the parameters a polish moves (a map's normal matrix would have a row per texel)."""
    return [fp for fp in problem.fitted if fp.kind == "constant"]


def bounded_step(normal: np.ndarray, gradient: np.ndarray, values: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray) -> np.ndarray | None:
    """The Gauss-Newton step ``-normal^-1 gradient`` from ``values`` inside [lo, hi] (each of shape (D,)): a
    channel the step would take past an end is put on that end and held there, and the others solve again with
    its move given, until none leaves its range. None where the normal matrix is not positive definite on the
    channels left free (its estimate is noise there: no step is better than a wild one) or anything is not finite."""
    normal = 0.5 * (np.asarray(normal, np.float64) + np.asarray(normal, np.float64).T)
    gradient = np.asarray(gradient, np.float64)
    values = np.asarray(values, np.float64)
    if not (np.all(np.isfinite(normal)) and np.all(np.isfinite(gradient))):  # a render that was not finite
        return None
    step = np.zeros_like(values)
    held = np.zeros(values.shape, bool)
    for _ in range(values.size):
        free = ~held
        if not free.any():
            break
        block = normal[np.ix_(free, free)]
        if np.any(np.linalg.eigvalsh(block) <= 0):
            return None
        # The held channels' moves are given: the free ones answer the gradient they leave.
        rhs = gradient[free] + normal[np.ix_(free, held)] @ step[held]
        step[free] = -np.linalg.solve(block, rhs)
        beyond = free & ((values + step < lo) | (values + step > hi))
        if not beyond.any():
            return step
        step[beyond] = np.clip(values + step, lo, hi)[beyond] - values[beyond]
        held |= beyond
    return step


def normal_equations(problem, answers: dict, keys: list, tangent_spp: int, residual_spp: int,
                     seed: int) -> tuple:
    """(normal (D, D), gradient (D,), gradient covariance (D, D)) of half the fitted views' squared residual in the
    channels of ``keys`` (fitted constants, in order), at ``answers``. Raises ``ForwardModeRefused``."""
    size = sum(fp.channels for fp in keys)
    normal, gradient, covariance = np.zeros((size, size)), np.zeros(size), np.zeros((size, size))
    problem.put_physical(answers)  # and again after each view's tangents, which leave their tracked leaves in place
    for v, sensor in enumerate(problem.sensors):
        target = np.asarray(problem.targets[v], np.float64)[..., :3]
        residuals = [problem.render(sensor, residual_spp, seed + 1009 * v + 2 * k)[..., :3] - target
                     for k in range(2)]
        leaves = _leaves(problem, answers)
        pairs = []
        for fp in keys:
            for c in range(fp.channels):
                pair = _tangent_pair(problem, leaves, fp, whole_direction(leaves[fp.key], c), sensor,
                                     tangent_spp, seed + 500_000 + 1009 * v + 10 * len(pairs))
                pairs.append([np.asarray(t, np.float64)[..., :3] for t in pair])
        first = np.stack([p[0] for p in pairs])  # (D, H, W, 3)
        second = np.stack([p[1] for p in pairs])
        # Two independent renders: their cross product has no noise-squared bias.
        a, b = first.reshape(len(pairs), -1), second.reshape(len(pairs), -1)
        normal += 0.5 * (a @ b.T + b @ a.T)
        gradient += 0.5 * (a @ residuals[0].ravel() + b @ residuals[1].ravel())
        # The gradient's noise, the tangents' and the residuals' both, from its two independent halves: their
        # difference over each tile of pixels (neighbouring pixels share a reconstruction filter's samples) has
        # four times the covariance of their mean.
        difference = (first * residuals[0] - second * residuals[1]).sum(axis=-1)
        tiles = np.stack([tile_sums(d[..., None], TILE).ravel() for d in difference])
        covariance += 0.25 * tiles @ tiles.T
        problem.put_physical(answers)
    return normal, gradient, covariance


def _with_step(answers: dict, keys: list, step: np.ndarray) -> dict:
    moved, start = dict(answers), 0
    for fp in keys:
        value = np.asarray(answers[fp.key], np.float64)
        flat = value.reshape(-1, fp.channels) + step[start:start + fp.channels]
        moved[fp.key] = np.clip(flat, fp.mapping.lo, fp.mapping.hi).reshape(value.shape)
        start += fp.channels
    return moved


def _channels_of(answers: dict, keys: list) -> np.ndarray:
    return np.concatenate([np.asarray(answers[fp.key], np.float64).reshape(-1, fp.channels)[0] for fp in keys])


def polish_constants(problem, answers: dict, spp: int, seed: int = 0, steps: int = POLISH_STEPS) -> Polish:
    """``answers`` {key: physical} with its fitted constants moved by judged Gauss-Newton steps (module
    docstring); ``spp`` the judge's samples per pixel. The scene is left as the last trial put it."""
    keys = polished_keys(problem)
    if not keys or steps <= 0:
        return Polish(dict(answers))
    judge = HeldOutJudge(problem, spp, seed=seed + 7919)
    dof = fitted_degrees_of_freedom(problem, answers)
    lo = np.concatenate([np.full(fp.channels, fp.mapping.lo, np.float64) for fp in keys])
    hi = np.concatenate([np.full(fp.channels, fp.mapping.hi, np.float64) for fp in keys])
    current = dict(answers)
    best = judge.residuals(current)
    start_loss = best_loss = judge.loss(best, dof)
    taken, variance, refused, last_error = 0, None, None, 0.0
    for k in range(steps):
        try:
            normal, gradient, covariance = normal_equations(problem, current, keys, TANGENT_SPP_FACTOR * spp, spp,
                                                            seed + 31 * k)
        except ForwardModeRefused as error:
            refused = str(error)
            break
        step = bounded_step(normal, gradient, _channels_of(current, keys), lo, hi)
        if step is None or not np.any(step):  # no step, or every channel held on the end it already lies on
            break
        inverse = np.linalg.inv(0.5 * (normal + normal.T))
        noise = np.maximum(np.diag(inverse @ covariance @ inverse), 0.0)
        kept = False
        for scale in (1.0, 0.5):
            trial = _with_step(current, keys, scale * step)
            squared = judge.residuals(trial)
            loss = judge.loss(squared, dof)
            if loss <= best_loss:
                last_error = judge.standard_error(squared, best)
                current, best, best_loss, kept = trial, squared, loss, True
                break
        if not kept:
            break
        taken += 1
        # What the step leaves: its own noise. (Not the share the judge refused as well: one estimate of a step can be
        # far off its mean where a few tiles estimate its noise, and counted, those made a constant's sigma three
        # times its error over six seeds; docs/fitting.md, "A Gauss-Newton polish of the constants".)
        variance = noise
    out = Polish(current)
    start = 0
    for fp in keys:
        entry = {"steps": taken, "loss_before": start_loss, "loss_after": best_loss,
                 "value_before": [float(x) for x in _channels_of(answers, [fp])],
                 "value_after": [float(x) for x in _channels_of(current, [fp])]}
        if taken:
            entry["last_standard_error"] = last_error
        if variance is not None:
            out.step_variance[fp.key] = variance[start:start + fp.channels]
            entry["distance_sigma"] = [float(x) for x in np.sqrt(out.step_variance[fp.key])]
        if refused:
            entry["note"] = f"{refused}: not polished"
        out.record[fp.name] = entry
        start += fp.channels
    if refused:
        # Said apart from the analysis's own note on the same refusal: that one names the sigma's fallback, this one
        # that the constants are the optimiser's last values, which the polish exists to correct.
        names = ", ".join(fp.name for fp in keys)
        out.warning = (f"{names}: not polished after the last step ({refused}); the optimiser's last values and "
                       "their sigma without the polish's distance")
    return out


__all__ = ["polish_constants", "bounded_step", "normal_equations", "polished_keys", "Polish", "POLISH_STEPS",
           "TANGENT_SPP_FACTOR"]
