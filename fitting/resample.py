"""Resampling maps between resolutions: box average when shrinking, bilinear when growing; the ladder's levels.

Pure numpy on (H, W[, C]) arrays, with texel centres at ``(i + 0.5) / n``. Used
to move a latent between ladder levels, to bring a truth and a fitted map to
one metric grid, and to choose the finest level the views can constrain.
"""
from __future__ import annotations

import numpy as np


def _linear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) bilinear interpolation weights, texel centres at (i + 0.5) / n, edges clamped."""
    pos = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    pos = np.clip(pos, 0, n_in - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w1 = pos - i0
    m = np.zeros((n_out, n_in))
    np.add.at(m, (np.arange(n_out), i0), 1 - w1)
    np.add.at(m, (np.arange(n_out), i1), w1)
    return m


def _area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) box-filter weights: each output bin averages the input bins it overlaps."""
    edges_in = np.arange(n_in + 1) / n_in
    edges_out = np.arange(n_out + 1) / n_out
    lo = np.maximum(edges_out[:-1, None], edges_in[None, :-1])
    hi = np.minimum(edges_out[1:, None], edges_in[None, 1:])
    m = np.clip(hi - lo, 0, None)
    return m / m.sum(axis=1, keepdims=True)


def resize(image, shape) -> np.ndarray:
    """Resample ``image`` (H, W[, C]) to ``shape`` = (h, w): box average when shrinking, bilinear when growing."""
    image = np.asarray(image, np.float64)
    squeeze = image.ndim == 2
    if squeeze:
        image = image[..., None]
    h, w = int(shape[0]), int(shape[1])
    H, W = image.shape[:2]
    my = _area_matrix(H, h) if h < H else _linear_matrix(H, h)
    mx = _area_matrix(W, w) if w < W else _linear_matrix(W, w)
    tmp = (my @ image.reshape(H, -1)).reshape(h, W, -1)  # rows first, then columns: two matrix products
    out = np.einsum("ywc,xw->yxc", tmp, mx, optimize=True)
    return out[..., 0] if squeeze else out


def level_shape(resolution: int, full_shape) -> tuple[int, int]:
    """(h, w) for a ladder level: the longer side is ``resolution``, the aspect of ``full_shape`` is kept."""
    H, W = full_shape[:2]
    if H >= W:
        return resolution, max(2, int(round(resolution * W / H)))
    return max(2, int(round(resolution * H / W))), resolution


def ladder(start: int, finest: int) -> list[int]:
    """Resolutions doubling from ``start`` up to ``finest`` (included)."""
    levels = [min(start, finest)]
    while levels[-1] < finest:
        levels.append(min(levels[-1] * 2, finest))
    return levels


def choose_finest(counts_at, full_shape, start: int, pixels_per_texel: float, cap: int | None = None) -> int:
    """The finest power-of-two-ladder resolution the views constrain.

    ``counts_at(shape) -> (h, w)`` pixel observations per texel. A level is
    allowed while the seen texels get at least ``pixels_per_texel`` pixel
    observations each on average: a map with more texels than the views have
    pixels is over-parameterised, and its per-texel gradient is mostly noise.
    """
    top = max(full_shape[:2]) if cap is None else min(cap, max(full_shape[:2]))
    best = min(start, top)
    for res in ladder(start, top):
        counts = counts_at(level_shape(res, full_shape))
        seen = np.count_nonzero(counts > 0)
        if seen == 0:
            break
        if counts.sum() / seen >= pixels_per_texel:
            best = res
        else:
            break
    return best


def level_for(progress: float, levels: list) -> int:
    """Ladder level at ``progress`` in [0, 1]: the finest level gets the second half of the budget, and the
    coarser ones share the first equally (measured against a split by texel counts: docs/fitting.md)."""
    count = len(levels)
    if count <= 1:
        return 0
    if progress >= 0.5:
        return count - 1
    return min(count - 2, int(progress * 2 * (count - 1)))


__all__ = ["resize", "level_shape", "ladder", "choose_finest", "level_for"]
