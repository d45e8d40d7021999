"""The Gauss-Newton polish of the fitted constants after the last step (fitting/polish.py)."""
import gc

import numpy as np

import materials  # noqa: F401

from fit_fixtures import holding_gradients, make_config, map_config, sphere_scene
from fitting import fit, open_fit, optimize
from fitting.polish import bounded_step
from fitting.problem import Problem
from fitting.select import HeldOutJudge


def test_the_step_solves_the_normal_equations_inside_the_range():
    normal = np.array([[4.0, 1.0], [1.0, 2.0]])
    gradient = np.array([0.4, -0.2])
    step = bounded_step(normal, gradient, np.array([0.5, 0.5]), np.zeros(2), np.ones(2))
    assert np.allclose(step, -np.linalg.solve(normal, gradient))


def test_a_channel_past_its_end_is_held_there_and_the_others_solve_given_its_move():
    # A long valley: the unbounded step takes the first channel to 1.3 (past 1), the second with it.
    normal = np.array([[1.0, -0.9], [-0.9, 1.0]])
    values = np.array([0.9, 0.3])
    free = -np.linalg.solve(normal, np.array([-0.1, 0.05]))
    assert values[0] + free[0] > 1.0
    step = bounded_step(normal, np.array([-0.1, 0.05]), values, np.zeros(2), np.ones(2))
    assert values[0] + step[0] == 1.0, "held on the end"
    # The second channel's equation with the first's move given: 1.0 * s1 = -(0.05 - 0.9 * 0.1).
    assert np.isclose(step[1], -(0.05 + normal[1, 0] * step[0]) / normal[1, 1])
    assert 0.0 <= values[1] + step[1] <= 1.0


def test_no_step_where_the_normal_matrix_is_noise_or_a_render_was_not_finite():
    # An estimate of J^T J from noisy products can come out indefinite: no step then, rather than a wild one.
    normal = np.array([[1.0, 2.0], [2.0, 1.0]])
    assert bounded_step(normal, np.array([0.1, 0.1]), np.full(2, 0.5), np.zeros(2), np.ones(2)) is None
    assert bounded_step(np.array([[-1.0]]), np.array([0.1]), np.array([0.5]), np.zeros(1), np.ones(1)) is None
    assert bounded_step(np.array([[1.0]]), np.array([np.nan]), np.array([0.5]), np.zeros(1), np.ones(1)) is None


def test_a_short_fit_of_two_constants_that_trade_is_polished_to_within_its_sigma(tmp_path, monkeypatch):
    """A gold sphere's metallic and roughness after 60 steps: Adam leaves them along the valley where less metal and
    a sharper lobe render alike (0.92 and 0.26 for a truth of 1 and 0.3), each value's own curvature large, so the
    analysis without the polish calls them settled (the metallic 8 sigma off); the judged Gauss-Newton steps bring
    both within their sigma."""
    config = make_config(sphere_scene(0.3), ["metallic", "roughness"], res=24, views=4, iterations=60, spp=4, seed=5)
    result = fit(config, tmp_path / "fit")
    truths = {"metallic": 1.0, "roughness": 0.3}
    for name, truth in truths.items():
        p = result.report["params"][name]
        polish = p["polish"]
        assert polish["steps"] >= 1 and polish["loss_after"] < polish["loss_before"], polish
        before, after = polish["value_before"][0], polish["value_after"][0]
        assert abs(after - truth) < abs(before - truth), (name, before, after)
        assert p["calibration"] == 1.0, (name, p["value"], p["sigma_median"])
    assert result.report["analysis_stages"]["polish"] > 0
    # The same fit analysed without it: confidently wrong.
    monkeypatch.setattr(optimize, "POLISH", False)
    run = open_fit(config, tmp_path / "fit")
    run.analyse()
    metallic = next(fp for fp in run.problem.fitted if fp.name == "metallic")
    off = abs(float(np.ravel(run.final[metallic.key])[0]) - truths["metallic"])
    assert off > 2 * float(np.max(run.sigma[metallic.key])), (run.final[metallic.key], run.sigma[metallic.key])
    assert run.polish == {}


def test_a_map_is_not_polished():
    result = fit(map_config(iterations=6))
    assert "polish" not in result.report["params"]["roughness"]
    assert "polish" not in result.report["analysis_stages"]


def test_the_unbiased_judge_leaves_out_the_renders_own_variance():
    """A squared residual holds the render's variance, which falls as 1 / spp; the product of two independent renders'
    residuals does not: its loss at the truth barely moves from 4 to 32 samples a pixel, the squared one's does."""
    problem = Problem.build(make_config(sphere_scene(0.3), ["metallic", "roughness"], res=24, views=4))
    truth = {fp.key: np.asarray(fp.truth, np.float64).reshape(np.shape(problem.start_value(fp)))
             for fp in problem.fitted}

    def loss_at_truth(unbiased, spp):
        judge = HeldOutJudge(problem, spp, unbiased=unbiased)
        return judge.loss(judge.residuals(truth), 0)

    loss = {(unbiased, spp): loss_at_truth(unbiased, spp) for unbiased in (False, True) for spp in (4, 32)}
    biased_drop = loss[False, 4] - loss[False, 32]
    assert biased_drop > 0.2 * loss[False, 32], loss
    assert abs(loss[True, 4] - loss[True, 32]) < 0.2 * biased_drop, loss


def test_a_refused_forward_render_leaves_the_constants_unpolished_and_says_so(tmp_path):
    """Where Dr.Jit refuses the tangent renders (another scene holds gradient-tracking values), the constants keep the
    optimiser's last values, each record names the cause and the report's warnings say they were not polished."""
    other = holding_gradients()
    config = make_config(sphere_scene(0.3), ["metallic", "roughness"], res=16, views=2, iterations=4, spp=4, seed=2)
    try:
        result = fit(config, tmp_path / "fit")
    finally:  # the later tests of this process need forward mode
        del other
        gc.collect()
    for name in ("metallic", "roughness"):
        polish = result.report["params"][name]["polish"]
        assert polish["steps"] == 0 and "not polished" in polish["note"], polish
        assert polish["value_after"] == polish["value_before"]
    line = next(w for w in result.report["warnings"] if "not polished after the last step" in w)
    assert line.startswith("metallic, roughness: ") and "another scene in this process" in line, line
