"""Model selection: the simplest model the views support, per parameter, and doing no harm.

After a fit, each parameter has three candidate answers:

- ``map``: the fitted map as it is. (Measured and left: putting back to the
  start the texels whose curvature says the views know less than the prior,
  or pulling every texel towards the start by its share of prior information,
  raised the held-out loss of a 16² stripes fit from 0.0022 to 0.0083: texels
  that no pixel hits directly still learn through their bilinear neighbours,
  which the diagonal curvature misses);
- ``constant``: one value per channel, the information-weighted mean of the
  map's texels (what a constant model's fit converges to where the problem is
  locally linear);
- ``held``: the start value (the views say nothing that improves on it).

The candidates are judged on every view (the fitted ones charged for each
degree of freedom, the held-out ones as they are: ``HeldOutJudge``), rendered
at common random numbers so that the difference between two candidates is not
render noise. Starting from every parameter as a map,
each parameter is replaced by its constant, then by its start value, whenever
that does not raise the held-out loss by more than two standard errors of the
difference (the per-pixel spread of the two candidates' squared residuals).
The report gives, per parameter, the model chosen and every candidate's loss.
"""
from __future__ import annotations

import numpy as np


from .resample import resize

#: Pixels per side of the tiles whose sums give the standard error of a difference (``HeldOutJudge``).
TILE = 8
#: A parameter whose single value's sigma is at least this share of the prior's spread has no evidence in the
#: views (they add less than half the information the range itself gives): it is held at its start.
NO_EVIDENCE = 0.7


def information_weighted_constant(answer: np.ndarray, sigma: np.ndarray, channels: int) -> np.ndarray:
    a = np.asarray(answer, np.float64).reshape(-1, channels)
    w = 1.0 / np.maximum(np.asarray(sigma, np.float64).reshape(-1, channels), 1e-9) ** 2
    return (w * a).sum(axis=0) / w.sum(axis=0)


def start_like(problem, fp, shape) -> np.ndarray:
    start = np.asarray(problem.start_value(fp), np.float64)
    if fp.kind == "constant" or start.ndim == 1:
        return np.broadcast_to(start.reshape(-1)[: fp.channels], shape).copy() if len(shape) > 1 else start
    return resize(start, shape[:2])


class HeldOutJudge:
    """Losses of candidate answers on every view, at common random numbers: the held-out views as they are, the
    fitted ones charged for each degree of freedom (Akaike's final prediction error, ``(n + k) / (n - k)``).

    Why both: held-out views alone can miss what a map explains (one held-out view that sees only one stripe
    of a two-stripe roughness preferred a constant, whose error was then above the start's); fitted views alone
    reward a map for explaining their noise, which the penalty takes back."""

    def __init__(self, problem, spp: int, seed: int = 5309):
        self.problem = problem
        self.views = [(s, t, False) for s, t in zip(problem.sensors, problem.targets)] + \
                     [(s, t, True) for s, t in zip(problem.held_sensors, problem.held_targets)]
        self.spp, self.seed = spp, seed
        self.fitted_pixels = sum(np.asarray(t)[..., :3].size for _, t, held in self.views if not held)

    @property
    def description(self) -> str:
        held = sum(1 for *_, h in self.views if h)
        return f"{len(self.views) - held} fitted views (penalised per degree of freedom) and {held} held-out views"

    def residuals(self, answers: dict) -> list:
        """Squared residual images (H, W, 3), one per view, in the order of ``self.views``."""
        self.problem.put_physical(answers)
        out = []
        for i, (sensor, target, _) in enumerate(self.views):
            image = self.problem.render(sensor, self.spp, self.seed + 101 * i)[..., :3]
            out.append((image - np.asarray(target)[..., :3]) ** 2)
        return out

    def loss(self, squared: list, dof: int) -> float:
        n = self.fitted_pixels
        fitted = sum(float(q.sum()) for q, (_, _, held) in zip(squared, self.views) if not held)
        held = sum(float(q.sum()) for q, (_, _, h) in zip(squared, self.views) if h)
        count = sum(q.size for q in squared)
        return (fitted * (n + dof) / max(n - dof, 1) + held) / max(count, 1)

    @staticmethod
    def standard_error(a: list, b: list, tile: int = TILE) -> float:
        """The standard error of the mean difference of two candidates' squared residuals, from sums over
        ``tile`` x ``tile`` pixel tiles: neighbouring pixels' differences are correlated (a smooth change of
        a map changes a patch of pixels together), so a per-pixel spread would understate it."""
        sums, count = [], 0
        for qa, qb in zip(a, b):
            d = (qa - qb).sum(axis=-1)
            h, w = d.shape
            count += qa.size
            hh, ww = -(-h // tile) * tile, -(-w // tile) * tile
            padded = np.zeros((hh, ww))
            padded[:h, :w] = d
            sums.append(padded.reshape(hh // tile, tile, ww // tile, tile).sum(axis=(1, 3)).ravel())
        sums = np.concatenate(sums)
        if sums.size < 2:
            return 0.0
        return float(np.sqrt(sums.size * sums.var(ddof=1)) / max(count, 1))


def degrees_of_freedom(answer: np.ndarray, model: str) -> int:
    return int(np.size(answer)) if model == "map" else (int(np.shape(answer)[-1]) if model == "constant" else 0)


def select_models(problem, answers: dict, sigma: dict, spp: int, constant_sigma: dict | None = None
                  ) -> tuple[dict, dict]:
    """(chosen answers {key: physical}, report {name: {"model", "evidence": {candidate: loss}}}); ``sigma`` weighs
    the texels in a map's constant candidate; ``constant_sigma`` {key: (C,)} is one value's sigma from the views'
    information alone (not how far the answer is from converged): where it is most of the prior's spread, the
    views carry no evidence and the parameter is held at its start."""
    no_evidence = {}
    for fp in problem.fitted:
        # A parameter seen only through its differences (a height) has an invisible constant direction by
        # definition: it says nothing about the evidence for its relief.
        if constant_sigma is not None and fp.key in constant_sigma and not fp.offset_invariant:
            prior = (fp.mapping.hi - fp.mapping.lo) / np.sqrt(12.0)
            no_evidence[fp.key] = bool(np.min(constant_sigma[fp.key]) >= NO_EVIDENCE * prior)
    candidates = {}
    for fp in problem.fitted:
        answer = np.asarray(answers[fp.key], np.float64)
        start = start_like(problem, fp, answer.shape)
        if fp.kind == "map":
            entry = {"map": answer, "held": start}
            if not fp.offset_invariant:  # a constant height is the flat start itself
                const = information_weighted_constant(answer, sigma[fp.key], fp.channels)
                entry["constant"] = np.broadcast_to(const, answer.shape).copy()
        else:
            entry = {"constant": answer, "held": start}
        candidates[fp.key] = entry
    judge = HeldOutJudge(problem, spp)
    chosen = {fp.key: ("map" if fp.kind == "map" else "constant") for fp in problem.fitted}

    def current(choice):
        return {key: candidates[key][model] for key, model in choice.items()}

    def dof(choice):
        return sum(degrees_of_freedom(candidates[k][m], m) for k, m in choice.items())

    best = judge.residuals(current(chosen))
    evidence = {fp.name: {chosen[fp.key]: judge.loss(best, dof(chosen))} for fp in problem.fitted}
    standard_errors = {fp.name: {} for fp in problem.fitted}
    for fp in problem.fitted:
        for simpler in ("constant", "held"):
            if simpler not in candidates[fp.key] or simpler == chosen[fp.key]:
                continue
            trial = dict(chosen, **{fp.key: simpler})
            squared = judge.residuals(current(trial))
            loss_trial, loss_best = judge.loss(squared, dof(trial)), judge.loss(best, dof(chosen))
            evidence[fp.name][simpler] = loss_trial
            standard_errors[fp.name][simpler] = judge.standard_error(squared, best)
            if loss_trial <= loss_best:
                chosen, best = trial, squared
        if no_evidence.get(fp.key) and chosen[fp.key] != "held":
            chosen = dict(chosen, **{fp.key: "held"})
            best = judge.residuals(current(chosen))
    report = {fp.name: {"model": chosen[fp.key] if fp.kind == "map" or chosen[fp.key] == "held" else "constant",
                        "evidence": evidence[fp.name],
                        "evidence_standard_error": standard_errors[fp.name],
                        **({"note": "the views carry less information about it than its range does: kept at "
                                    "its start"} if no_evidence.get(fp.key) else {}),
                        "judged_on": judge.description}
              for fp in problem.fitted}
    return current(chosen), report


__all__ = ["select_models", "information_weighted_constant", "HeldOutJudge", "NO_EVIDENCE"]
