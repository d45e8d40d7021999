"""Coarser maps: a fitted map at its ladder's coarser levels, each a candidate of fewer degrees of freedom.

The ladder fixes a map's finest level before the fit, from how many pixels see each texel
(``fitting.resample.choose_finest``), and spends the second half of the budget there. Where the views support
only a coarser map, the finest level's extra texels are spent on noise and on trades with the material's
other maps (the ``smooth`` corpus case ended worse at 120 s than at 40 s), and nothing chose the resolution
by evidence. So each coarser level of the ladder offers the fitted map brought down to it, and the judge
(``fitting.select``) weighs it like any other model, charged for its own texels.

A coarse texel holds the information-weighted mean of the fine texels whose centres it holds (weights
``1 / sigma²``, a prior of the range's spread around the map's mean, so a coarse texel no view sees keeps
the mean and the prior's spread). Within UV islands where the map has an atlas (``fitting.islands``): only the
texels of the coarse texel's own island count, and the map is brought back up island by island, as the fit's
own ladder does. The candidate is that coarse map brought back to the fine grid (bilinear, as the renderer
reads a coarse texture), so ``maps/<param>.exr`` stays on one grid whatever the judge picks.

A coarse texel's sigma is the least-squares sigma of its mean (floored, like a region's, by the whole
parameter's coupled variance over the texel's share of the map's information) plus the detail the coarse map
cannot draw: the mean excess, beyond their own noise, of the squared differences between its *resolved* fine
texels and the coarse map's reconstruction there. A truth with detail at the finest level must not report a
coarse map's confidence.
"""
from __future__ import annotations

import numpy as np

from .islands import IslandAtlas, nearest_texel, parent_texels
from .regions import RESOLVED_SIGMA, floored_variance, texel_evidence
from .resample import resize

#: The variance of a map's texel whose truth may hold a border the map's grid cannot place, as a share of the squared
#: detail beyond the next coarser level (``resolution_variance``; read at each selection, so that a reanalysis can
#: change it: 0 turns the term off).
RESOLUTION_SHARE = 16.0 / 27.0
#: How many of the ladder's coarser levels are offered (the nearest first): each costs the judge one render of
#: every view, and the levels further down the ladder are what the region models already cover.
COARSER_LEVELS = 2


def coarser_shapes(levels_shapes: list, fine_shape) -> list[tuple[int, int]]:
    """The coarser ladder levels' (h, w) to offer for a map of ``fine_shape``, the nearest first."""
    fine = (int(fine_shape[0]), int(fine_shape[1]))
    shapes = [tuple(int(v) for v in s[:2]) for s in levels_shapes]
    coarser = [s for s in shapes if s[0] * s[1] < fine[0] * fine[1]]
    return list(dict.fromkeys(reversed(coarser)))[:COARSER_LEVELS]


def coarser_map(answer, sigma, shape, lo: float, hi: float, atlas=None, whole_variance=None):
    """(answer, sigma, terms), the first two on ``answer``'s grid (h, w, C): the map brought down to ``shape`` and back
    up (see the module docstring). ``atlas``: the map's ``IslandAtlas`` or None; ``whole_variance`` (C,): the
    variance of the parameter moved as a whole (``fitting.uncertainty``), the floor of each coarse texel's. ``terms``
    {term: variance like the answer}: what the sigma is made of (``fitting.uncertainty.SIGMA_TERMS``), the coarse
    texels' least squares ("information") and the detail they cannot draw ("model_spread")."""
    answer = np.asarray(answer, np.float64)
    fine_shape, channels = answer.shape[:2], answer.shape[-1]
    coarse_shape = (int(shape[0]), int(shape[1]))
    n = coarse_shape[0] * coarse_shape[1]
    a, s, w, mean, prior_var = texel_evidence(answer, sigma, lo, hi)

    parent = parent_texels(fine_shape, coarse_shape)
    keep = np.ones(parent.shape, bool)
    if atlas is not None:  # a fine texel counts only towards a coarse texel of its own island
        fine_labels, coarse_labels = atlas.labels(fine_shape).ravel(), atlas.labels(coarse_shape).ravel()
        keep = (fine_labels >= 0) & (fine_labels == coarse_labels[parent])

    def per_coarse(values):  # (N, C) fine values summed into their coarse texels -> (n, C)
        return np.stack([np.bincount(parent[keep], weights=values[keep, c], minlength=n) for c in range(channels)], -1)

    # Disjoint blocks: the regions' weighted least squares (``fit_regions``) with a diagonal normal matrix.
    information = per_coarse(w)
    values = (per_coarse(w * a) + mean / prior_var) / (information + 1.0 / prior_var)
    variance = floored_variance(1.0 / (information + 1.0 / prior_var), information, w.sum(axis=0), whole_variance,
                                prior_var)
    values = np.clip(values, lo, hi)
    nearest = None  # a coarse texel of no island (a gutter) reads its nearest island texel, as the ladder's do
    if atlas is not None:
        valued = np.bincount(parent[keep], minlength=n) > 0
        if valued.any():
            nearest = nearest_texel(valued.reshape(coarse_shape))
            values, variance = values[nearest], variance[nearest]

    def up(image):
        image = image.reshape(*coarse_shape, channels)
        return (atlas.resize(image, fine_shape) if atlas is not None else resize(image, fine_shape)).reshape(-1, channels)

    reconstruction = np.clip(up(values), lo, hi)
    # The detail the coarse map cannot draw, seen in the resolved fine texels beyond their noise.
    resolved = (s <= RESOLVED_SIGMA * (hi - lo)) & keep[:, None]
    excess = np.where(resolved, np.maximum((a - reconstruction) ** 2 - s ** 2, 0.0), 0.0)
    counts = per_coarse(resolved.astype(np.float64))
    detail = np.where(counts > 0, per_coarse(excess) / np.maximum(counts, 1.0), 0.0)
    if nearest is not None:
        detail = detail[nearest]
    total = np.minimum(variance + detail, prior_var)
    fine_sigma = np.sqrt(np.clip(up(total), 0.0, prior_var))
    terms = {"information": np.clip(up(variance), 0.0, prior_var).reshape(answer.shape),
             "model_spread": np.clip(up(detail), 0.0, prior_var).reshape(answer.shape)}
    return reconstruction.reshape(answer.shape), fine_sigma.reshape(answer.shape), terms


def plain_coarser(answer, shape, atlas=None, seen=None) -> np.ndarray:
    """``answer`` (h, w, C) brought down to ``shape`` and back up within islands (``IslandAtlas.resize``: the plain
    mean of each coarse texel's fine texels of its own island, drawn back by island-restricted bilinear weights), as
    ``coarser_map`` does but unweighted: the next coarser level that ``resolution_variance``'s derivation takes.
    ``atlas``: the map's ``IslandAtlas`` or None (one island). ``seen`` (h, w) bool or None: the texels some view
    sees, taken as islands of their own (a texel no view sees shows its start, no border of the truth's: neither a
    coarse texel's mean nor the bilinear reconstruction of a seen texel reads it).

    Weighted by the views' information, a coarse texel follows its one confident fine texel, whose detail then
    vanishes however far its neighbours lie: the metalness sphere's two confident misses were each such a texel, at
    0.73 and 0.59 between neighbours at 0 and 1 whose sigma was the prior's (docs/fitting.md, "The grid's term
    against the plain mean")."""
    answer = np.asarray(answer, np.float64)
    fine_shape = answer.shape[:2]
    labels = np.zeros(fine_shape, np.int64) if atlas is None else np.asarray(atlas.labels(fine_shape))
    if seen is not None and np.shape(seen) == fine_shape:
        labels = np.where(np.asarray(seen, bool), labels, -1)
    islands = IslandAtlas(labels)
    return islands.resize(islands.resize(answer, shape), fine_shape)


def resolution_variance(answer, shape, atlas=None, seen=None) -> np.ndarray:
    """Per texel, the variance of the finest map's answer that its grid leaves: ``RESOLUTION_SHARE`` of the squared
    detail ``d`` beyond the next coarser level (``shape``), the plain mean of its texels within islands
    (``plain_coarser``; ``atlas``, ``seen`` as there; nought where no view sees the texel, which draws no
    compromise across a border).

    Where the truth has a border inside a texel (a label's edge, metal against paint), the texel's truth, its
    texture's mean there, depends on where the border lies, which views that resolve the map's texels and no finer
    cannot place: the bilinear map draws a compromise across it, the views' optimum at this grid, which the
    curvature calls certain (14 of the 64² metalness sphere's 16 texels of sigma at most 0.05 lay on such borders
    and held all their misses, 4.3 sigma off in RMS; WaterBottle's maps at their truth on its 32² grid render 4 to 9 %
    worse than the fit, on 256² better: docs/fitting.md, "The map's grid in its sigma"). A step of height ``h`` between
    neighbouring texels leaves a detail of ``h / 4`` (the step on a coarser texel's edge) to ``3 h / 8`` (through
    its middle) beyond the next coarser level, the mean of its texels drawn back bilinearly; a border anywhere in
    the texel gives the texel's mean a variance of ``h² / 12``, so ``16 d² / 27`` to ``4 d² / 3``: the term takes
    the lower end (a smooth field's own curvature reads as detail too, where nothing is lost; the coarser grid moved
    by half a coarse texel would put every step through a middle, and give the flat texels beside it a term of ``h /
    8``'s: not taken)."""
    answer = np.asarray(answer, np.float64)
    seen = np.asarray(seen, bool) if seen is not None and np.shape(seen) == answer.shape[:2] else None
    if seen is not None and not seen.any():
        return np.zeros_like(answer)
    variance = RESOLUTION_SHARE * (answer - plain_coarser(answer, shape, atlas, seen)) ** 2
    if seen is not None:
        variance[~seen] = 0.0
    return variance


__all__ = ["coarser_shapes", "coarser_map", "plain_coarser", "COARSER_LEVELS", "resolution_variance",
           "RESOLUTION_SHARE"]
