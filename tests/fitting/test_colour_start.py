"""The colour start (fitting/colour_start.py): majorise-minimise steps of the least squares in a colour map."""
import numpy as np
import pytest

import materials  # noqa: F401

from fitting import config_from_dict, fit
from fitting.config import ConfigError
from fitting.colour_start import colour_params, colour_start
from fitting.problem import Problem

from fit_fixtures import colour_problem, colour_sphere_scene, make_config  # noqa: E402


def _render_loss(problem, values, spp=128):
    """Half the squared residual summed over the fitted views at many samples (the render noise's share small)."""
    problem.put_physical(values)
    total = 0.0
    for v, sensor in enumerate(problem.sensors):
        image = problem.render(sensor, spp, 4242 + v)
        target = np.asarray(problem.target_tensors[v].numpy()).reshape(image.shape)
        total += 0.5 * float(np.sum((image - target) ** 2))
    return total


def test_the_colour_start_recovers_a_colour_map_when_the_rest_is_known():
    """With roughness and metallic at the truth, the least squares in the base colour is the truth itself: two
    steps from grey land near it on the seen texels, and the loss falls (a majorise-minimise step never
    raises it)."""
    config = make_config(colour_sphere_scene(), ["base_color"], res=24, views=4, start_resolution=8,
                         max_resolution=8)
    problem = Problem.build(config)
    fp = problem.fitted[0]
    starts = {fp.key: problem.start_value(fp)}
    assert np.allclose(starts[fp.key], 0.5)
    found, record = colour_start(problem, starts, spp=8, seed=0)
    assert record["params"] == ["base_color"] and record["seconds"] > 0
    before = problem.map_errors(starts)["base_color"]
    after = problem.map_errors(found)["base_color"]
    assert after < 0.3 * before, f"base colour RMSE {before:.3f} -> {after:.3f}"
    assert _render_loss(problem, found) < 0.5 * _render_loss(problem, starts)
    # Texels that no pixel's bilinear lookup reaches (unseen, and no seen neighbour) keep their start: D is zero.
    seen = np.pad(np.asarray(fp.coverage) > 0, 1)
    near = np.zeros_like(seen)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(seen, dy, 0), dx, 1)
    far = ~near[1:-1, 1:-1]
    assert np.allclose(found[fp.key][far], 0.5)


def test_the_colour_start_lowers_the_loss_with_the_other_parameters_at_their_start():
    """Metallic and roughness at 0.5 (not the truth): the colour found is the best *given* them, and the loss
    at many samples is lower than grey's."""
    config = make_config(colour_sphere_scene(), ["base_color", "roughness", "metallic"], res=24, views=4,
                         start_resolution=8, max_resolution=8)
    problem = Problem.build(config)
    starts = {fp.key: problem.start_value(fp) for fp in problem.fitted}
    found, _ = colour_start(problem, starts, spp=8, seed=0)
    assert [problem.fitted[i].name for i in range(3) if problem.fitted[i].key in found] == ["base_color"]
    moved = {**starts, **found}
    assert _render_loss(problem, moved) < _render_loss(problem, starts)


def test_a_fit_reports_its_colour_start_and_respects_init_and_the_switch():
    base = dict(iterations=2, start_resolution=8, max_resolution=8)
    result = fit(make_config(colour_sphere_scene(), ["base_color"], **base))
    record = result.report["colour_start"]
    assert record is not None and record["params"] == ["base_color"]
    assert record["map_error"]["base_color"] < result.report["params"]["base_color"]["rmse_initial"]
    # A start the user gives is kept; the switch turns it off.
    given = make_config(colour_sphere_scene(), ["base_color"], init={"base_color": 0.5}, **base)
    assert colour_params(Problem.build(given)) == []
    assert fit(given).report["colour_start"] is None
    off = make_config(colour_sphere_scene(), ["base_color"], colour_start=False, **base)
    assert fit(off).report["colour_start"] is None


def test_the_switch_must_be_a_boolean():
    with pytest.raises(ConfigError, match="fit.colour_start must be true or false"):
        config_from_dict({"scene": {"scene_dict": colour_sphere_scene(), "environment": "sky"},
                          "fit": {"params": ["base_color"], "colour_start": "yes"}})


def test_a_scene_still_holding_gradient_tracking_maps_skips_the_colour_start_with_a_reason():
    """Dr.Jit refuses a forward-mode render while another live scene holds a gradient-tracking value put into a
    bitmap (seen: every joint corpus case after another fit in its process). The start is skipped, the scene
    put back at its start, and the reason recorded; once that scene is gone, the start runs."""
    import gc

    import drjit as dr
    from fit_fixtures import sphere_scene, stripes

    other = Problem.build(make_config(sphere_scene(stripes()), ["roughness"], start_resolution=8, max_resolution=8))
    rough = other.fitted[0]
    other.put_physical({rough.key: np.full_like(other.start_value(rough), 0.4)}, track=[rough.key])
    problem, starts = colour_problem()
    found, record = colour_start(problem, starts, spp=8, seed=0)
    assert found == {} and "skipped" in record["skipped"] and record["params"] == ["base_color"]
    key = problem.fitted[0].key
    assert not dr.grad_enabled(problem.params[key])
    assert np.allclose(np.asarray(problem.params[key].numpy()), 0.5)
    del other, rough
    gc.collect()
    found, record = colour_start(problem, starts, spp=8, seed=0)
    assert key in found and "skipped" not in record


def test_the_tutorial_loop_leaves_its_scene_without_gradient_tracking_maps():
    """Its answer goes back into the scene detached, so a colour start after it (its result still held) runs."""
    import drjit as dr
    from fitting.baseline import baseline_fit

    config = make_config(colour_sphere_scene(), ["base_color"], res=16, views=2)
    result = baseline_fit(config, seconds=0.2, resolution=8, spp=2, max_steps=3)
    held = result["problem"]
    assert result["steps"] >= 1
    assert not any(dr.grad_enabled(held.params[fp.key]) for fp in held.fitted)
    problem, starts = colour_problem()
    found, record = colour_start(problem, starts, spp=8, seed=0)
    assert problem.fitted[0].key in found and "skipped" not in record
