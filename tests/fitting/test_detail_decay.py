"""The decay of a map's detail (``fit.detail_decay``, ``Latents.shrink_detail``): a texel whose gradient is noise
stops walking, a detail the gradient pulls towards is kept by how sharply it is seen (up to ``1 / decay`` latent
units), the detail is measured within each coarse texel's island, and the first level is left alone."""
import numpy as np

import drjit as dr
import mitsuba as mi

import materials  # noqa: F401
from materials.fittable import Fittable
from fitting.islands import IslandAtlas
from fitting.latents import Latents
from fitting.mappings import ClampMapping
from fitting.params import FittedParam


def _param(levels=(4, 8), islands=None):
    shape = (levels[-1], levels[-1], 1)
    return FittedParam(name="roughness", key="obj.bsdf.roughness.data", kind="map", channels=1,
                       value_type="tensor", declaration=Fittable(), mapping=ClampMapping(-50.0, 50.0),
                       full_shape=shape, truth=None, levels=list(levels), islands=islands)


def _detail(latent: np.ndarray) -> np.ndarray:
    """The latent minus its 2 x 2 block means (the detail beyond the next coarser level)."""
    h, w = latent.shape[:2]
    means = latent.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
    return latent.reshape(h, w) - np.repeat(np.repeat(means, 2, 0), 2, 1)


def _walk(decay: float, steps: int, pull=None, noise: float = 1e-3, seed: int = 3, size: int = 8) -> np.ndarray:
    """Adam at the finest level on gradients of noise (``noise`` their spread), plus, with ``pull``, those of
    a quadratic of curvature 1e-3 around the latents ``pull``."""
    fp = _param((size // 2, size))
    latents = Latents([fp], 0.8, 0.99, detail_decay=decay)
    latents.set_physical(fp, np.zeros((size // 2, size // 2, 1)), 0)
    latents.set_level(fp, 1)
    draws = np.random.default_rng(seed).normal(scale=noise, size=(steps, size, size, 1)).astype(np.float32)
    centre = None if pull is None else mi.TensorXf(np.asarray(pull, np.float32))
    for g in draws:
        grad = mi.TensorXf(g)
        if centre is not None:
            grad = grad + 1e-3 * (dr.detach(latents.latent(fp.key)) - centre)
        dr.set_grad(latents.latent(fp.key), grad)
        latents.step({fp.key: 0.05})
    return np.asarray(latents.latent(fp.key).numpy(), np.float64)


def test_noise_alone_walks_without_the_decay_and_stays_put_with_it():
    """Adam moves a texel by about its rate whatever its gradient's size: on noise alone the detail grows with the
    steps (a random walk). With the decay it settles at a size that more steps do not change."""
    free_short, free_long = (np.std(_detail(_walk(0.0, n, size=32))) for n in (100, 400))
    held_short, held_long = (np.std(_detail(_walk(1.0, n, size=32))) for n in (100, 400))
    assert free_long > 1.5 * free_short, f"without the decay the walk grows: {free_short:.3f} -> {free_long:.3f}"
    assert held_long < 1.2 * held_short, f"with the decay it must not grow: {held_short:.3f} -> {held_long:.3f}"
    assert held_long < 0.5 * free_long, f"the decay must hold the walk: {held_long:.3f} against {free_long:.3f}"


def test_a_detail_the_gradient_pulls_towards_is_kept_by_how_well_it_is_seen():
    """At rest Adam's normalised pull, ``H e / sqrt(n² + H² e²)`` (``e`` the texel's offset from where the pull
    wants it, ``n`` the gradient noise's spread: at most 1), balances the decay's ``decay * detail``. So a detail
    keeps most of itself where one step sees it sharply (``s = n / H`` small), about half where one step's noise
    is as large as the detail, and never more than ``1 / decay`` latent units (the cap, measured)."""
    checker = np.where((np.indices((8, 8)).sum(axis=0) % 2) == 0, 1.0, -1.0)[..., None]

    def kept(amplitude, noise):
        target = amplitude * checker
        found = _walk(1.0, 300, pull=target, noise=noise)
        return np.sum(_detail(found) * _detail(target)) / np.sum(_detail(target) ** 2)

    sharp, poor, large = kept(0.3, 1e-4), kept(0.3, 1e-3), kept(2.0, 1e-5)
    assert sharp > 0.85, f"a sharply seen detail must stay ({sharp:.2f} of it kept)"
    assert 0.35 < poor < 0.7, f"a detail seen as poorly as it is large keeps about half ({poor:.2f})"
    assert 0.4 < large < 0.6, f"a detail of 2 latent units is cut to about 1 / decay = 1 ({large:.2f} kept)"


def test_the_detail_is_measured_within_each_coarse_texel_and_island():
    rng = np.random.default_rng(0)
    labels = np.zeros((8, 8), np.int64)
    labels[:, 3:] = 1  # the island seam runs through a column of 2 x 2 blocks
    labels[6:, 6:] = -1  # and a gutter corner
    fp = _param(islands=IslandAtlas(labels))
    latents = Latents([fp], 0.8, 0.99, detail_decay=1.0)
    latents.set_physical(fp, np.zeros((4, 4, 1)), 0)
    latents.set_level(fp, 1)
    start = rng.normal(size=(8, 8, 1))
    detail = np.asarray(latents.detail(fp, mi.Float(start.ravel().astype(np.float32))), np.float64).reshape(8, 8)
    start = start[..., 0]
    for i in range(0, 8, 2):
        for j in range(0, 8, 2):
            block = (slice(i, i + 2), slice(j, j + 2))
            for label in np.unique(labels[block]):
                part = labels[block] == label
                a = start[block][part]
                np.testing.assert_allclose(detail[block][part], a - a.mean(), atol=1e-5,
                                           err_msg="each texel's detail is within its own island's part")


def test_the_first_level_is_left_alone():
    fp = _param()
    latents = Latents([fp], 0.8, 0.99, detail_decay=1.0)
    latents.set_physical(fp, np.zeros((4, 4, 1)), 0)
    assert latents.detail(fp, mi.Float(np.ones(16, np.float32))) is None, "level 0: nothing coarser"
    start = np.random.default_rng(1).normal(size=(4, 4, 1))
    latents.set_latent(fp.key, start)
    latents.shrink_detail(fp, 0.5)
    np.testing.assert_allclose(np.asarray(latents.latent(fp.key).numpy()), start, atol=1e-6)
