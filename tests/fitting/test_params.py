"""Parameterisation: mappings round-trip (numpy and Dr.Jit), resampling, the ladder, latents across levels."""
import numpy as np
import pytest

import materials  # noqa: F401
from materials.fittable import Fittable
from fitting.mappings import ClampMapping, SigmoidMapping, make_mapping
from fitting.params import FittedParam
from fitting.resample import choose_finest, ladder, level_shape, resize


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
def test_drjit_forward_equals_numpy_and_its_gradient_is_the_slope(name, rng):
    """The step maps Dr.Jit latents: same values as numpy, and Dr.Jit's derivative matches finite differences."""
    import drjit as dr
    import mitsuba as mi

    m = make_mapping(name, 0.0, 2.0)
    x = rng.uniform(-3, 3, size=50) if name == "sigmoid" else rng.uniform(0.1, 1.9, size=50)
    xd = mi.Float(x)
    dr.enable_grad(xd)
    y = m.forward(xd)
    np.testing.assert_allclose(y.numpy(), m.forward(x), rtol=1e-5, atol=1e-6)
    dr.backward(dr.sum(y))
    h = 1e-6
    fd = (m.forward(x + h) - m.forward(x - h)) / (2 * h)
    np.testing.assert_allclose(dr.grad(xd).numpy(), fd, rtol=1e-4, atol=1e-6)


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
                       value_type="tensor", declaration=Fittable(), mapping=SigmoidMapping(0.0, 1.0),
                       full_shape=shape, truth=None, levels=[4, 8, 16])


def test_latents_move_across_levels_and_keep_a_constant():
    from fitting.latents import Latents

    fp = _map_param()
    latents = Latents([fp], 0.8, 0.99)
    latents.set_physical(fp, fp.start_value(0.3, 0), 0)
    assert latents.estimate(fp.key).shape == (4, 4, 1)
    latents.set_level(fp, 2)
    assert latents.estimate(fp.key).shape == (16, 16, 1)
    assert np.allclose(latents.estimate(fp.key), 0.3, atol=1e-6), "a constant map stays constant across levels"


def test_the_first_adam_step_is_a_sign_step_at_the_rate():
    """drjit.opt.Adam with bias correction: the first step moves every texel by the rate, whatever its gradient."""
    import drjit as dr
    import mitsuba as mi
    from fitting.latents import Latents

    fp = _map_param((4, 4, 1))
    fp.levels = [4]
    latents = Latents([fp], 0.8, 0.99)
    latents.set_physical(fp, fp.start_value(0.5, 0), 0)
    g = np.linspace(-1e-7, 2e-7, 16).reshape(4, 4, 1).astype(np.float32)
    g[0, 0, 0] = 3e-8
    dr.set_grad(latents.latent(fp.key), mi.TensorXf(g))
    latents.step({fp.key: 0.1})
    step = np.asarray(latents.latent(fp.key).numpy())
    np.testing.assert_allclose(step, -0.1 * np.sign(g), rtol=1e-3)


def test_a_checkpoint_round_trip_restores_latents_and_adam_state():
    import drjit as dr
    import mitsuba as mi
    from fitting.latents import Latents

    fp = _map_param((4, 4, 1))
    fp.levels = [4]
    a = Latents([fp], 0.8, 0.99)
    a.set_physical(fp, fp.start_value(0.4, 0), 0)
    rng = np.random.default_rng(1)
    grads = [rng.normal(scale=1e-6, size=(4, 4, 1)).astype(np.float32) for _ in range(3)]
    for g in grads[:2]:
        dr.set_grad(a.latent(fp.key), mi.TensorXf(g))
        a.step({fp.key: 0.05})
        a.fold_average(0.9)
    b = Latents([fp], 0.8, 0.99)
    b.load_arrays(a.to_arrays(), dict(a.levels), dict(a.level_steps))
    for latents in (a, b):
        dr.set_grad(latents.latent(fp.key), mi.TensorXf(grads[2]))
        latents.step({fp.key: 0.05})
        latents.fold_average(0.9)
    np.testing.assert_allclose(b.latent(fp.key).numpy(), a.latent(fp.key).numpy(), rtol=1e-6)
    np.testing.assert_allclose(b.estimate(fp.key), a.estimate(fp.key), rtol=1e-6)


def test_levels_beyond_the_views_go_past_their_resolution_and_leave_the_metric_grid_there(monkeypatch):
    """``problem.LEVELS_BEYOND_VIEWS``: the ladder goes that many levels past the finest one the views resolve (the
    ``pixels_per_texel`` rule), the metric grid and its truth stay at the views' level; 0 stops where they do."""
    from fit_fixtures import make_config, sphere_scene, stripes
    from fitting import problem as problem_module
    from fitting.problem import Problem

    def built(beyond):
        monkeypatch.setattr(problem_module, "LEVELS_BEYOND_VIEWS", beyond)
        config = make_config(sphere_scene(stripes(64)), ["roughness"], res=24, views=3, start_resolution=4,
                             pixels_per_texel=1.0)
        return Problem.build(config).fitted[0]

    views = built(0)
    finer = built(1)
    assert views.levels[-1] < 64, "the views' own level must leave room for one more"
    assert finer.levels == views.levels + [2 * views.levels[-1]]
    assert finer.metric_shape == views.metric_shape == (views.levels[-1], views.levels[-1])
    np.testing.assert_array_equal(finer.truth_metric, views.truth_metric)
    np.testing.assert_array_equal(finer.metric_coverage, views.metric_coverage)
    assert finer.coverage.shape == (2 * views.levels[-1],) * 2
