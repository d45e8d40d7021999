"""How much of a map's detail the views support, around the simpler model chosen for it.

A map answered by constants (per region, or one) carries in its sigma the spread of the map's resolved texels
around their regions' means (``fitting.regions.region_sigmas``, the "model_spread" term): a truth that varies within
a region must not be reported with a constant's confidence. But that spread is the map's deviations, and a map's
deviations are the truth's detail *and* the map's own error, which its sigma does not always cover (measured on the
``piecewise`` case, whose truth is constant per region: its resolved roughness texels lie 2.5 to 15 sigma off at the
90th percentile, so every region read 0.02 to 0.10 of spread and 37 % of the texels stayed wider than 0.05, though
the refitted regions are 0.003 off).

The views tell the two apart. Give the chosen answer ``v`` the map's detail ``d`` (each resolved texel's deviation
from its region's mean) scaled by ``k``: to first order the loss is ``L(k) = L(0) - 2 k b + k² c``, with ``c`` the
detail's own effect on the renders and ``b`` its agreement with what ``v`` leaves unexplained. Where the truth is
``v`` plus a detail ``delta`` and the map holds ``delta + e``, ``b / c`` is the share of the detail that is the
truth's, ``Var(delta) / (Var(delta) + Var(e))`` when the error is independent of it. Three losses at common random
numbers give it: ``L(1)`` and ``L(-1)`` beside ``L(0)``, ``c = (L(1) + L(-1) - 2 L(0)) / 2`` and
``b = (L(-1) - L(1)) / 4``. The share is taken at its upper bound at ``SEEN_ERRORS`` standard errors, clipped to
[0, 1], and the model's spread becomes that share of the detail's whole variance (its mean square, which holds the
map's error too: ``Var(delta)`` is the share of ``Var(delta) + Var(e)``), never more than the spread was. Where the
detail's effect on the renders is within noise (``c`` under ``SEEN_ERRORS`` standard errors) the views say nothing
about it, and the spread is kept whole. The detail is cut, texel by texel, to what the answer can take both ways
inside the range (``within_range``), so that the two renders are the one quadratic's two ends.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .regions import resolved_deviations
from .resample import resize

#: Whether the chosen models' spreads are checked against the views (read at each selection, so that a reanalysis can
#: compare the same fits with and without it).
DETAIL_CHECK = True
#: Standard errors by which the detail's effect on the renders must stand out before the views' verdict on it counts,
#: and by which the supported share is taken at its upper bound.
SEEN_ERRORS = 2.0
#: The models whose sigma holds a spread of the map's texels that this check weighs.
CHECKED_MODELS = ("regions", "constant")


@dataclass
class DetailCheck:
    """One parameter's check: the losses with the map's detail added (``plus``), taken away (``minus``) and
    without it (``none``), what they give (``curvature`` = 2 c, ``slope`` = 4 b, with standard errors), and the share
    of the model's spread kept (``share``; ``estimate``: b / c, None where the renders do not see the detail)."""

    none: float
    plus: float
    minus: float
    slope: float
    slope_error: float
    curvature: float
    curvature_error: float
    estimate: float | None
    share: float
    #: a region model's regions, each measured on the pixels that see it: [{"share", "estimate", "pixels"}]
    regions: list | None = None

    def as_dict(self) -> dict:
        out = {"share": self.share, "estimate": self.estimate,
               "losses": {"without detail": self.none, "with detail": self.plus, "detail reversed": self.minus},
               "curvature": self.curvature, "curvature_standard_error": self.curvature_error,
               "slope": self.slope, "slope_standard_error": self.slope_error}
        if self.regions is not None:
            out["regions"] = self.regions
        return out


def quadratic(judge, none: list, plus: list, minus: list, masks: list | None = None) -> DetailCheck:
    """The check's figures from the squared residual images (one per view of ``judge``) without the detail, with it
    and with it reversed, over the pixels of ``masks`` ((H, W) bool per view; None: every pixel), each loss the mean
    over every view's pixels (no charge per degree of freedom: the three share one model's)."""
    if masks is not None:
        none, plus, minus = ([q * m[..., None] for q, m in zip(images, masks)] for images in (none, plus, minus))
    count = max(sum(q.size for q in none), 1)
    l0, lp, lm = (sum(float(q.sum()) for q in images) / count for images in (none, plus, minus))
    slope_error = judge.standard_error(minus, plus)
    curvature_error = judge.standard_error([p + m for p, m in zip(plus, minus)], [2.0 * q for q in none])
    estimate, share = supported_share(l0, lp, lm, slope_error, curvature_error)
    return DetailCheck(l0, lp, lm, lm - lp, slope_error, lp + lm - 2.0 * l0, curvature_error, estimate, share)


def region_pixels(problem, judge, fp, labels: np.ndarray) -> list:
    """(H, W) int per view of ``judge``: the region of ``labels`` (a partition's grid) that each pixel's centre sees
    on the shapes carrying ``fp``, -1 where it sees none of them."""
    from .views import pixel_texels, shapes_for_key

    shapes = shapes_for_key(problem.scene, fp.key)
    flat = np.asarray(labels).ravel()
    out = []
    for sensor, _, _ in judge.views:
        texel = pixel_texels(problem.scene, sensor, shapes, labels.shape)
        out.append(np.where(texel >= 0, flat[np.maximum(texel, 0)], -1))
    return out


def supported_share(none: float, plus: float, minus: float, slope_error: float,
                    curvature_error: float) -> tuple[float | None, float]:
    """(estimate, share) from the three losses (see the module docstring): the share of the detail the views
    support, b / c, and its upper bound at ``SEEN_ERRORS`` standard errors clipped to [0, 1]; (None, 1) where the
    detail's effect on the renders (2 c) is not ``SEEN_ERRORS`` standard errors above zero."""
    curvature, slope = plus + minus - 2.0 * none, minus - plus
    if not curvature > SEEN_ERRORS * curvature_error:
        return None, 1.0
    estimate = slope / (2.0 * curvature)
    upper = (slope + SEEN_ERRORS * slope_error) / (2.0 * curvature)
    return float(estimate), float(np.clip(upper, 0.0, 1.0))


def detail_of(pick, answer, sigma, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(detail, raw) of the map around ``pick``'s model, each on ``pick``'s grid, or None where it has no detail.
    ``detail``: each resolved texel's deviation from its regions' mean (``fitting.regions.resolved_deviations``; one
    region for a constant), 0 for the others; ``raw``: each region's mean squared deviation over its resolved texels,
    painted on its texels, the variance the detail holds before any of it is charged to the map's noise."""
    answer = np.asarray(answer, np.float64)
    channels = answer.shape[-1]
    texels = answer.size // channels
    regions = pick.regions if pick.model == "regions" else None
    shares = regions.shares if regions is not None else np.ones((texels, 1))
    s = np.asarray(sigma, np.float64).reshape(-1, channels)
    deviation, weight, total = resolved_deviations(shares, answer, s, lo, hi)
    deviation = np.where(weight.sum(axis=1) > 0, deviation, 0.0)
    if not np.any(np.abs(deviation) > 1e-9):
        return None
    per_region = np.where(total > 0, (weight * deviation[:, None, :] ** 2).sum(axis=0) / np.maximum(total, 1e-300),
                          0.0)
    target = np.shape(pick.answer)
    raw = regions.painted(per_region, 0.0) if regions is not None else per_region[0]
    deviation = deviation.reshape(answer.shape)
    if target[:2] != answer.shape[:2]:
        deviation = resize(deviation, target[:2]).reshape(target)
    return deviation, np.broadcast_to(raw, target)


def within_range(base, detail, lo: float, hi: float) -> np.ndarray:
    """``detail`` cut, texel by texel, to what ``base`` can take both ways inside [lo, hi]: clipped on one side only,
    the two renders would not be the one quadratic's two ends (a metal's region at 1 cannot go up)."""
    room = np.minimum(base - lo, hi - base)
    return np.sign(detail) * np.minimum(np.abs(detail), np.maximum(room, 0.0))


def check_spreads(problem, judge, chosen: dict, best: list, answers: dict, sigma: dict) -> tuple[dict, dict]:
    """(chosen, {key: DetailCheck}): each map answered by a model of ``CHECKED_MODELS`` whose sigma holds a
    "model_spread" term has that term kept at the share of the map's detail the views support (module docstring),
    a region model's region by region. ``chosen`` {key: Candidate}, ``best`` its squared residuals on ``judge``;
    ``answers`` and ``sigma`` {key: array}: the fitted maps and their sigmas."""
    checks = {}
    for fp in problem.fitted:
        pick = chosen.get(fp.key)
        if (fp.kind != "map" or pick is None or pick.model not in CHECKED_MODELS or pick.sigma is None
                or not pick.terms or "model_spread" not in pick.terms):
            continue
        spread = np.broadcast_to(np.asarray(pick.terms["model_spread"], np.float64), np.shape(pick.sigma))
        if not np.any(spread > 0.0):
            continue
        lo, hi = fp.mapping.lo, fp.mapping.hi
        found = detail_of(pick, answers[fp.key], sigma[fp.key], lo, hi)
        if found is None:
            continue
        base = np.asarray(pick.answer, np.float64)
        detail, raw = within_range(base, found[0], lo, hi), found[1]
        if not np.any(np.abs(detail) > 1e-9):
            continue
        trials = []
        for sign in (1.0, -1.0):
            trial = {key: c.answer for key, c in chosen.items()}
            trial[fp.key] = base + sign * detail
            trials.append(judge.residuals(trial))
        plus_sq, minus_sq = trials
        check = quadratic(judge, best, plus_sq, minus_sq)
        share = np.full(np.shape(pick.sigma), check.share)
        if pick.model == "regions" and pick.regions is not None:
            # Each region on the pixels that see it: a region whose spread is the truth's and one whose spread is
            # its map's error, measured together, would each get the mixture's share.
            labels = pick.regions.partition.labels
            pixels = region_pixels(problem, judge, fp, labels)
            check.regions = []
            per_region = np.empty((pick.regions.partition.count, 1))
            for region in range(per_region.shape[0]):
                masks = [p == region for p in pixels]
                seen = int(sum(m.sum() for m in masks))
                one = quadratic(judge, best, plus_sq, minus_sq, masks) if seen else None
                per_region[region] = one.share if one is not None else 1.0
                check.regions.append({"share": float(per_region[region, 0]), "pixels": seen,
                                      "estimate": None if one is None else one.estimate})
            share = np.broadcast_to(pick.regions.painted(per_region, check.share), np.shape(pick.sigma))
        checks[fp.key] = check
        if np.any(share < 1.0):
            # The truth's share of the detail's whole variance (its noise included: the share is of the detail as
            # the map holds it), never more than the spread it replaces.
            kept = np.minimum(spread, share * raw)
            variance = np.asarray(pick.sigma, np.float64) ** 2 - (spread - kept)
            terms = dict(pick.terms, model_spread=kept)
            chosen = dict(chosen, **{fp.key: replace(pick, sigma=np.sqrt(np.maximum(variance, 1e-12)), terms=terms)})
    return chosen, checks


__all__ = ["check_spreads", "supported_share", "detail_of", "within_range", "quadratic", "region_pixels",
           "DetailCheck", "DETAIL_CHECK", "SEEN_ERRORS"]
