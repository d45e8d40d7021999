"""Metrics that mean something: map error over the texels the views see, image PSNR on held-out views."""
from __future__ import annotations

import numpy as np

from .islands import majority_labels, parent_texels
from .resample import resize


def seen_mask(coverage, threshold: float = 0.0) -> np.ndarray:
    """Texels with more than ``threshold`` pixel observations; (h, w) bool."""
    cov = np.asarray(coverage)
    if cov.ndim == 3:
        cov = cov[..., 0]
    return cov > threshold


def resolved_mask(coverage, min_density: float = 1.0) -> np.ndarray:
    """Seen texels that the views also *resolve*: at least ``min_density`` pixels per texel around them.

    ``coverage`` counts the pixel rays landing on each texel (at the metric resolution). A texel hit by one
    ray is seen, but where the pixels are sparser than the texels (a sphere's poles, where a row of texels
    shrinks to a point; a surface seen edge-on) the views constrain only an average over several texels.
    The density is the 3 x 3 mean of the counts, so single hits between empty texels do not pass.
    """
    cov = np.asarray(coverage, np.float64)
    cov = cov[..., 0] if cov.ndim == 3 else cov
    h, w = cov.shape
    padded = np.pad(cov, 1, mode="edge")
    density = sum(padded[i:i + h, j:j + w] for i in range(3) for j in range(3)) / 9.0
    return (cov > 0) & (density >= min_density)


def map_rmse(fitted, truth, coverage=None, resolution=None, offset_invariant: bool = False,
             mask=None) -> dict:
    """RMSE between a fitted map and the truth over the seen texels.

    Both maps (and the coverage) are resampled to ``resolution`` (h, w)
    (default: the coverage's) — box-averaged when shrinking, bilinear when
    growing; a coarse fitted map is first reconstructed bilinearly (as the
    renderer interpolates it) at 4x ``resolution``. ``offset_invariant`` removes each map's mean over the seen texels
    first (a height is seen only through its slopes) and divides by the truth's
    seen range, so 0.05 means 5 % of the relief. Constants (1-D) compare directly.
    ``mask`` (h, w bool at ``resolution``) replaces the seen set, e.g. ``resolved_mask(coverage)``.
    Returns ``{"rmse", "seen_fraction", "texels"}`` (the fraction is of the mask when one is given).
    """
    fitted = np.asarray(fitted, np.float64)
    truth = np.asarray(truth, np.float64)
    if truth.ndim == 1 or fitted.ndim == 1:
        f = fitted.ravel() if fitted.ndim == 1 else fitted.reshape(-1, fitted.shape[-1]).mean(axis=0)
        t = truth.ravel() if truth.ndim == 1 else truth.reshape(-1, truth.shape[-1]).mean(axis=0)
        return {"rmse": float(np.sqrt(np.mean((f - t) ** 2))), "seen_fraction": 1.0, "texels": 1}
    if fitted.ndim == 2:
        fitted = fitted[..., None]
    if truth.ndim == 2:
        truth = truth[..., None]
    if resolution is None:
        resolution = np.shape(coverage)[:2] if coverage is not None else truth.shape[:2]
    # The map as the renderer sees it: bilinear between texel centres. A map coarser than 4x the metric
    # resolution is first reconstructed bilinearly at 4x, then box-averaged like the truth; comparing its
    # raw texels instead would charge a 64² map for not being the box average of a 2048² one.
    fine = (min(4 * resolution[0], max(truth.shape[0], resolution[0])),
            min(4 * resolution[1], max(truth.shape[1], resolution[1])))
    if fitted.shape[0] < fine[0] or fitted.shape[1] < fine[1]:
        fitted = resize(fitted, fine)
    f = resize(fitted, resolution)
    t = resize(truth, resolution)
    if mask is not None:
        mask = np.asarray(mask, bool)
    elif coverage is None:
        mask = np.ones(resolution, bool)
    else:
        cov = np.asarray(coverage, np.float64)
        cov = cov[..., 0] if cov.ndim == 3 else cov
        if cov.shape != tuple(resolution):
            cov = resize(cov, resolution)
        mask = cov > 0
    return grid_rmse(f, t, mask, offset_invariant)


def grid_rmse(fitted, truth, mask, offset_invariant: bool = False) -> dict:
    """``map_rmse``'s figures for a fitted map and the truth already on one grid (h, w, C), over ``mask`` (h, w)."""
    f, t, mask = np.asarray(fitted, np.float64), np.asarray(truth, np.float64), np.asarray(mask, bool)
    if not mask.any():
        return {"rmse": float("nan"), "seen_fraction": 0.0, "texels": 0}
    fs, ts = f[mask], t[mask]
    if fs.shape[-1] != ts.shape[-1]:
        fs, ts = fs[..., :1], ts[..., :1]
    if offset_invariant:
        fs = fs - fs.mean(axis=0)
        ts = ts - ts.mean(axis=0)
        span = float(ts.max() - ts.min()) or 1.0
        fs, ts = fs / span, ts / span
    return {"rmse": float(np.sqrt(np.mean((fs - ts) ** 2))), "seen_fraction": float(mask.mean()),
            "texels": int(mask.sum())}


class IslandGrid:
    """The metric grid of a map on a UV atlas: each grid texel holds the mean over the texels of *its own* island
    (the island most of its texels belong to, ``fitting.islands.majority_labels``) of the truth at the texture's
    resolution, or of a map finer than the grid (a region model on its partition's grid); a map on the grid is
    compared texel for texel, and a coarser one interpolated bilinearly onto it, as ``map_rmse`` does. A grid
    texel that holds no island texel (a gutter) is no surface, and is not scored (``surface``).

    Why: a plain box average mixes texels of far-apart parts of the surface and the gutters' fill, values no
    render shows. Measured on the ``atlas`` corpus case (54 shuffled islands, roughness on a 32² grid): the
    truth brought down within its islands renders within 1 % of the truth's loss, yet read 0.059 off the plain
    box; the constant start read 0.072 where it is 0.115 off the islands' texels (docs/fitting.md, "Observation and
    metrics"; ``benchmarks/atlas_metric.py``)."""

    def __init__(self, texture_labels: np.ndarray, shape):
        self.texture_labels = np.asarray(texture_labels, np.int64)
        self.shape = (int(shape[0]), int(shape[1]))
        self.labels = majority_labels(self.texture_labels, self.shape)
        self._by_shape = {}
        self.surface = self._operator(self.texture_labels.shape)[2].reshape(self.shape) > 0

    def _labels_at(self, shape) -> np.ndarray:
        if tuple(shape) == self.texture_labels.shape:
            return self.texture_labels
        if shape[0] * shape[1] > self.texture_labels.size:  # finer than the texture: nearest
            return self.texture_labels.ravel()[parent_texels(shape, self.texture_labels.shape)].reshape(shape)
        return majority_labels(self.texture_labels, shape)

    def _operator(self, shape) -> tuple:
        """(parent, keep, counts) for images of (h, w) ``shape``: each texel's grid texel, whether it is of that
        grid texel's island, and how many such texels each grid texel holds."""
        shape = (int(shape[0]), int(shape[1]))
        if shape in self._by_shape:
            return self._by_shape[shape]
        labels = self._labels_at(shape).ravel()
        parent = parent_texels(shape, self.shape)
        keep = (labels >= 0) & (labels == self.labels.ravel()[parent])
        counts = np.bincount(parent[keep], minlength=self.shape[0] * self.shape[1]).astype(np.float64)
        if shape != self.texture_labels.shape:  # the texture's own (a 2048² one: 36 MB) is used once or twice
            self._by_shape[shape] = (parent, keep, counts)
        return parent, keep, counts

    def mean(self, image) -> np.ndarray:
        """(h, w, C): the island means of ``image`` (H, W[, C]) at its own resolution; a grid texel with none of
        its island's texels there takes the plain box average (it is no surface, or too small at that
        resolution, and is not scored)."""
        image = np.asarray(image, np.float64)
        image = image.reshape(*image.shape[:2], -1)
        parent, keep, counts = self._operator(image.shape[:2])
        flat = image.reshape(-1, image.shape[-1])
        sums = np.stack([np.bincount(parent[keep], weights=flat[keep, c], minlength=counts.size)
                         for c in range(flat.shape[1])], -1)
        plain = resize(image, self.shape).reshape(counts.size, -1)
        out = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1.0)[:, None], plain)
        return out.reshape(*self.shape, -1)

    def answer(self, image) -> np.ndarray:
        """(h, w, C): a fitted map on the grid: one coarser than the grid interpolated bilinearly onto it (as the
        renderer reads it between texel centres), one finer brought down island by island."""
        image = np.asarray(image, np.float64)
        image = image.reshape(*image.shape[:2], -1)
        if image.shape[0] < self.shape[0] or image.shape[1] < self.shape[1]:
            image = resize(image, self.shape)
        return self.mean(image)


def error_by_group(fitted, truth, sigma, seen, groups: dict, offset_invariant: bool = False) -> dict:
    """Where a map's error and its calibration's misses lie: per group of texels, its share of the seen texels,
    its RMSE, its mean error (fit minus truth: a bias), ``z_rms`` (the errors over their sigma, root mean square:
    1 where the sigma is right for Gaussian errors, above where it claims too much), its share of the squared
    error, its calibration (texels within 2 sigma of the truth) and its share of the misses.

    ``fitted``, ``truth``, ``sigma``: (h, w, C) or (h, w) on one grid (the metric grid; a texel misses when its
    largest channel error is beyond 2 sigma, as the report's calibration takes it); ``seen`` (h, w) bool;
    ``groups`` {name: (h, w) bool}, each taken within the seen texels (they may overlap). ``offset_invariant``:
    both maps lose their seen mean first (a height). A group of no seen texel reads ``texels: 0`` only."""
    def channels(a):
        a = np.asarray(a, np.float64)
        return a[..., None] if a.ndim == 2 else a

    f, t, s = channels(fitted), channels(truth), channels(sigma).max(axis=-1)
    seen = np.asarray(seen, bool)
    if offset_invariant and seen.any():
        f, t = f - f[seen].mean(axis=0), t - t[seen].mean(axis=0)
    squared = ((f - t) ** 2).mean(axis=-1)
    miss = np.abs(f - t).max(axis=-1) > 2.0 * s
    mean_error = (f - t).mean(axis=-1)
    z_squared = squared / np.maximum(s, 1e-12) ** 2
    total_squared, total_misses, count = float(squared[seen].sum()), int(miss[seen].sum()), int(seen.sum())
    out = {}
    for name, mask in groups.items():
        mask = np.asarray(mask, bool) & seen
        n = int(mask.sum())
        if n == 0:
            out[name] = {"texels": 0}
            continue
        out[name] = {"texels": n, "share_of_seen": n / count, "rmse": float(np.sqrt(squared[mask].mean())),
                     "mean_error": float(mean_error[mask].mean()), "z_rms": float(np.sqrt(z_squared[mask].mean())),
                     "share_of_squared_error": float(squared[mask].sum() / total_squared) if total_squared else 0.0,
                     "calibration": float(1.0 - miss[mask].mean()),
                     "share_of_misses": float(miss[mask].sum() / total_misses) if total_misses else 0.0}
    return out


def psnr(image, target, peak: float | None = None) -> float:
    """PSNR in dB of ``image`` against ``target`` (peak: the target's 99.5th percentile, HDR-safe)."""
    image = np.asarray(image, np.float64)
    target = np.asarray(target, np.float64)
    if peak is None:
        peak = float(np.percentile(target, 99.5)) or 1.0
    mse = float(np.mean((np.clip(image, 0, peak) - np.clip(target, 0, peak)) ** 2))
    return float("inf") if mse == 0 else float(10 * np.log10(peak * peak / mse))


__all__ = ["seen_mask", "resolved_mask", "map_rmse", "grid_rmse", "IslandGrid", "error_by_group", "psnr"]
