"""Sobolev preconditioning of a map's steps: move smooth fields, not single noisy texels.

A texel's gradient is mostly noise when few pixels see it, and a height map's
low frequencies get almost no gradient at all (shading sees slopes, and the
gradient of a slope term with respect to a smooth height mode shrinks with its
frequency). Both are cured by the reparameterisation of Nicolet et al.,
"Large Steps in Inverse Rendering of Geometry" (SIGGRAPH Asia 2021), applied to
an image grid instead of a mesh:

    latent = P u,   P = (I + lambda L)^-1,   L the grid Laplacian (Neumann borders)

so the optimiser steps ``u``: its gradient is ``P g`` (a low-pass of the texel
gradient, averaging the noise of ~lambda neighbours) and its step reaches the
latent as ``P du`` (a smooth change). ``lambda`` is in texels² of the current
ladder level: the smoothing radius is about ``sqrt(lambda)`` texels.

``P`` is applied exactly with FFTs of the mirrored grid (the even extension
makes the periodic Laplacian the Neumann one), O(n log n) per call.
"""
from __future__ import annotations

import numpy as np

_EIGEN_CACHE: dict = {}


def _eigenvalues(h: int, w: int) -> np.ndarray:
    """Eigenvalues of the 5-point Laplacian on the mirrored (2h, 2w) periodic grid."""
    key = (h, w)
    if key not in _EIGEN_CACHE:
        ky = 2.0 - 2.0 * np.cos(np.pi * np.arange(2 * h) / h)
        kx = 2.0 - 2.0 * np.cos(np.pi * np.arange(2 * w) / w)
        _EIGEN_CACHE[key] = ky[:, None] + kx[None, :]
    return _EIGEN_CACHE[key]


def smooth(array: np.ndarray, lam: float) -> np.ndarray:
    """``(I + lam L)^-1 array`` per channel, for an (h, w) or (h, w, c) grid with Neumann borders.

    Symmetric and positive definite (so it is its own adjoint), it keeps the mean (the constant field is
    its eigenvector with eigenvalue 1) and damps a mode of Laplacian eigenvalue k by 1 / (1 + lam k).
    """
    a = np.asarray(array, np.float64)
    if lam <= 0 or a.ndim < 2:
        return a.copy()
    squeeze = a.ndim == 2
    if squeeze:
        a = a[..., None]
    h, w = a.shape[:2]
    # Even (mirror) extension: periodic on the (2h, 2w) grid, symmetric about the borders.
    ext = np.concatenate([a, a[::-1]], axis=0)
    ext = np.concatenate([ext, ext[:, ::-1]], axis=1)
    spectrum = np.fft.fft2(ext, axes=(0, 1))
    spectrum /= (1.0 + lam * _eigenvalues(h, w))[..., None]
    out = np.real(np.fft.ifft2(spectrum, axes=(0, 1)))[:h, :w]
    return out[..., 0] if squeeze else out


def laplacian(array: np.ndarray) -> np.ndarray:
    """The 5-point Laplacian with Neumann borders (the operator ``smooth`` inverts as ``I + lam L``)."""
    a = np.asarray(array, np.float64)
    squeeze = a.ndim == 2
    if squeeze:
        a = a[..., None]
    p = np.pad(a, ((1, 1), (1, 1), (0, 0)), mode="edge")
    out = 4 * a - p[:-2, 1:-1] - p[2:, 1:-1] - p[1:-1, :-2] - p[1:-1, 2:]
    return out[..., 0] if squeeze else out


__all__ = ["smooth", "laplacian"]
