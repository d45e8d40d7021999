"""Parameterisation: mappings round-trip, chain rule, resampling, the resolution ladder."""
import numpy as np
import pytest

import materials  # noqa: F401
from fitting.params import (ClampMapping, FittedParam, SigmoidMapping, choose_finest, ladder, level_shape,
                            make_mapping, resize, short_name)


@pytest.mark.parametrize("lo,hi", [(0.0, 1.0), (1.0, 256.0), (-0.5, 0.5)])
def test_sigmoid_round_trip(lo, hi, rng):
    m = SigmoidMapping(lo, hi)
    p = rng.uniform(lo + 0.01 * (hi - lo), hi - 0.01 * (hi - lo), size=200)
    back = m.forward(m.inverse(p))
    assert np.max(np.abs(back - p)) < 1e-9 * (hi - lo) + 1e-12, "sigmoid(logit(p)) must give p back"
    x = rng.normal(scale=20, size=500)
    y = m.forward(x)
    assert np.all((y >= lo) & (y <= hi)), "every latent value must map inside the range"


def test_sigmoid_inverse_of_bounds_is_finite():
    m = SigmoidMapping(0.0, 1.0)
    x = m.inverse(np.array([0.0, 1.0]))
    assert np.all(np.isfinite(x)), f"bounds must map to finite latents, got {x}"
    assert abs(m.forward(x[0])) < 1e-3 and abs(m.forward(x[1]) - 1) < 1e-3


@pytest.mark.parametrize("name", ["sigmoid", "clamp"])
def test_slope_matches_finite_differences(name, rng):
    m = make_mapping(name, 0.0, 2.0)
    x = rng.uniform(-3, 3, size=50) if name == "sigmoid" else rng.uniform(0.1, 1.9, size=50)
    h = 1e-6
    fd = (m.forward(x + h) - m.forward(x - h)) / (2 * h)
    assert np.allclose(m.slope(x), fd, rtol=1e-5, atol=1e-8)


def test_clamp_projects_back_into_range():
    m = ClampMapping(0.0, 1.0)
    assert np.array_equal(m.project(np.array([-0.5, 0.3, 1.7])), np.array([0.0, 0.3, 1.0]))


def test_resize_area_average_and_constants(rng):
    image = rng.uniform(size=(8, 12, 2))
    small = resize(image, (4, 6))
    expected = image.reshape(4, 2, 6, 2, 2).mean(axis=(1, 3))
    assert np.allclose(small, expected), "an integer-factor shrink must be the box average"
    const = np.full((5, 7, 1), 0.37)
    for shape in [(13, 3), (2, 2), (40, 40)]:
        assert np.allclose(resize(const, shape), 0.37), f"resizing a constant to {shape} must keep it"


def test_resize_non_integer_shrink_keeps_the_mean(rng):
    image = rng.uniform(size=(47, 91, 1))
    small = resize(image, (8, 16))
    assert abs(small.mean() - image.mean()) < 0.01


def test_ladder_and_level_shape():
    assert ladder(8, 64) == [8, 16, 32, 64]
    assert ladder(8, 48) == [8, 16, 32, 48]
    assert ladder(16, 8) == [8]
    assert level_shape(64, (944, 1839, 1)) == (33, 64), "the longer side gets the resolution, aspect kept"
    assert level_shape(32, (256, 256, 3)) == (32, 32)


def test_choose_finest_stops_where_texels_lack_pixels():
    # 1000 observations spread evenly over the map: at 8x8 each texel sees ~15, at 16x16 ~4, at 32x32 ~1.
    rng = np.random.default_rng(0)
    uv = rng.uniform(size=(1000, 2))

    def counts(shape):
        h, w = shape
        c = np.zeros(shape)
        np.add.at(c, ((uv[:, 1] * h).astype(int), (uv[:, 0] * w).astype(int)), 1)
        return c

    assert choose_finest(counts, (256, 256, 1), start=4, pixels_per_texel=3.5) == 16
    assert choose_finest(counts, (256, 256, 1), start=4, pixels_per_texel=10) == 8
    assert choose_finest(counts, (256, 256, 1), start=4, pixels_per_texel=3.5, cap=8) == 8


def _map_param(shape=(16, 16, 1)):
    return FittedParam(name="roughness", key="obj.bsdf.roughness.data", kind="map", channels=shape[2],
                       mapping=SigmoidMapping(0.0, 1.0), full_shape=shape, levels=[4, 8, 16])


def test_fitted_param_levels_upsample_the_latent():
    fp = _map_param()
    fp.initialise(0.3)
    assert fp.shape == (4, 4, 1)
    fp.set_level(2)
    assert fp.shape == (16, 16, 1)
    assert np.allclose(fp.physical(), 0.3), "a constant map stays constant across levels"


def test_latent_gradient_is_the_chain_rule(rng):
    fp = _map_param()
    fp.latent = rng.normal(size=fp.shape)
    weights = rng.normal(size=fp.shape)  # loss = sum(weights * physical)
    analytic = fp.latent_gradient(weights)
    h = 1e-6
    x0 = fp.latent.copy()
    fp.latent = x0 + h
    up = np.sum(weights * fp.physical(), axis=None)
    fp.latent = x0 - h
    down = np.sum(weights * fp.physical(), axis=None)
    fp.latent = x0
    # Perturbing all texels at once: the sum of per-texel derivatives.
    assert abs(analytic.sum() - (up - down) / (2 * h)) < 1e-5 * np.abs(analytic).sum()


def test_constant_param_gradient_sums_texels():
    fp = FittedParam(name="r", key="a.roughness.data", kind="constant", channels=1,
                     mapping=SigmoidMapping(0.0, 1.0), full_shape=(1,))
    fp.initialise(0.5)
    g = fp.latent_gradient(np.ones((2, 2, 1)))
    assert np.allclose(g, 4 * 0.25), "d/dx of 4 texels at sigmoid's centre (slope 1/4)"


def test_short_name():
    assert short_name("obj.bsdf.roughness.data") == "roughness"
    assert short_name("sphere.bsdf.metallic.value") == "metallic"
    assert short_name("plane.bsdf.scale") == "scale"


def test_sobolev_smoothing_inverts_i_plus_lambda_laplacian(rng):
    from fitting.precondition import laplacian, smooth

    a = rng.normal(size=(13, 21, 2))
    b = rng.normal(size=(13, 21, 2))
    for lam in (0.5, 7.0):
        x = smooth(a, lam)
        np.testing.assert_allclose(x + lam * laplacian(x), a, atol=1e-10)
        assert abs(x.mean() - a.mean()) < 1e-12, "the mean (the constant mode) is kept"
        assert np.std(np.diff(x, axis=1)) < np.std(np.diff(a, axis=1)), "high frequencies are damped"
    assert abs(np.sum(smooth(a, 3.0) * b) - np.sum(a * smooth(b, 3.0))) < 1e-9, "self-adjoint"
    np.testing.assert_array_equal(smooth(a, 0.0), a)
