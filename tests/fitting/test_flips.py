"""The other explanation of a metallic-roughness material (fitting/flips.py): a metal for a dielectric whose base
colour absorbs the difference, region by region, judged on the views."""
import numpy as np

import materials  # noqa: F401

from fit_fixtures import make_config
from fitting.flips import flipped, try_flips
from fitting.problem import Problem
from fitting.select import Candidate, HeldOutJudge
from scenes.images import bitmap_texture

COLOURS = np.array([[0.7, 0.2, 0.1], [0.1, 0.3, 0.6]])


def test_a_flip_keeps_the_reflectance_under_broad_light():
    rng = np.random.default_rng(4)
    m = rng.uniform(0, 1, (6, 6, 1))
    c = rng.uniform(0.2, 0.5, (6, 6, 3))
    reflectance = c * (1 - m) + (0.04 * (1 - m) + c * m)
    np.testing.assert_allclose(flipped(m, c, 0.0) + 0.04, reflectance)  # a dielectric: C' diffuse + 0.04 specular
    np.testing.assert_allclose(flipped(m, c, 1.0), reflectance)  # a metal: C' specular only
    assert flipped(np.ones((1, 1, 1)), np.full((1, 1, 3), 0.01), 0.0).min() == 0.0  # clipped, never negative


def _two_colour_dielectric(n=8):
    colour = np.empty((n, n, 3), np.float32)
    colour[:, : n // 2], colour[:, n // 2:] = COLOURS[0], COLOURS[1]
    material = {"type": "gltf_pbr", "base_color": bitmap_texture(colour, "linear", 3),
                "metallic": bitmap_texture(np.zeros((n, n, 1), np.float32), "linear", 1), "roughness": 0.4}
    return {"ball": {"type": "sphere", "bsdf": material}}, colour


def _judge_and_candidates(problem, metallic, colour):
    keys = {fp.name: fp.key for fp in problem.fitted}
    chosen = {keys["metallic"]: Candidate("map", metallic, np.full(metallic.shape, 0.02), metallic.size),
              keys["base_color"]: Candidate("map", colour, np.full(colour.shape, 0.02), colour.size)}
    judge = HeldOutJudge(problem, 16)
    dof = sum(c.dof for c in chosen.values())
    best = judge.residuals({key: c.answer for key, c in chosen.items()})
    return keys, chosen, judge, best, judge.loss(best, dof), dof


def test_a_dielectric_taken_for_a_metal_is_flipped_back_and_the_truth_is_kept():
    scene, colour = _two_colour_dielectric()
    problem = Problem.build(make_config(scene, ["base_color", "metallic"], res=24, views=4, iterations=1))
    # The wrong explanation: metal everywhere, its colour the dielectric's reflectance (what a fit started at
    # metallic 0.5 can settle in).
    truth_m = np.zeros((8, 8, 1))
    metal_colour = flipped(truth_m, colour.astype(np.float64), 1.0)
    keys, chosen, judge, best, loss, dof = _judge_and_candidates(problem, np.ones((8, 8, 1)), metal_colour)
    chosen, _, new_loss, reports = try_flips(problem, judge, chosen, best, loss, dof)
    report = reports["metallic"].as_dict()
    assert report["partition"] == "base colour (2)" and len(report["taken"]) == 2, report
    assert new_loss < 0.5 * loss
    np.testing.assert_allclose(chosen[keys["metallic"]].answer, 0.0)
    np.testing.assert_allclose(chosen[keys["base_color"]].answer, colour, atol=1e-6)  # C + 0.04 - 0.04
    # From the truth itself no flip is taken: a metal of these colours renders differently (its reflections
    # tinted, no diffuse lobe), so both regions are decided.
    keys, chosen, judge, best, loss, dof = _judge_and_candidates(problem, truth_m, colour.astype(np.float64))
    chosen, _, _, reports = try_flips(problem, judge, chosen, best, loss, dof)
    report = reports["metallic"].as_dict()
    assert report["taken"] == [] and report["decided"] == [0, 1], report
    np.testing.assert_allclose(chosen[keys["metallic"]].answer, 0.0)


def test_where_a_metal_and_a_dielectric_render_alike_the_start_is_kept_and_the_sigma_covers_both():
    """Near-black colours: a dielectric's white 4 % reflection and a metal's of nearly the same level look alike
    (the issue's ambiguity). Measured on this scene: the red-black region's flip renders within the margin (held
    at the start, 0.5), the blue-black one's 1.3 % worse (decided: kept at the truth). Held or ambiguous, both
    ends lie within two sigma; no region is flipped away from the truth."""
    scene, colour = _two_colour_dielectric()
    dark = np.array([[0.02, 0.01, 0.01], [0.01, 0.01, 0.03]])
    colour[:, :4], colour[:, 4:] = dark[0], dark[1]
    scene["ball"]["bsdf"]["base_color"] = bitmap_texture(colour, "linear", 3)
    problem = Problem.build(make_config(scene, ["base_color", "metallic"], res=24, views=4, iterations=1))
    keys, chosen, judge, best, loss, dof = _judge_and_candidates(problem, np.zeros((8, 8, 1)),
                                                                 colour.astype(np.float64))
    chosen, _, _, reports = try_flips(problem, judge, chosen, best, loss, dof)
    report = reports["metallic"].as_dict()
    assert report["taken"] == [] and report["held"] + report["ambiguous"], report
    metallic = chosen[keys["metallic"]]
    held = np.zeros((8, 8), bool)
    held[:, :4] = 0 in report["held"] + report["ambiguous"]
    held[:, 4:] = 1 in report["held"] + report["ambiguous"]
    answer, sigma = metallic.answer[..., 0], metallic.sigma[..., 0]
    # Inside the held regions (one texel in from the border, where the shares are whole):
    inner = held & np.pad(np.ones((8, 6), bool), ((0, 0), (1, 1)))
    for end in (0.0, 1.0):
        assert np.all(np.abs(answer[inner] - end) <= 2 * sigma[inner])
    np.testing.assert_allclose(answer[inner], 0.5)
    np.testing.assert_allclose(answer[~held], 0.0)


def test_the_picks_the_flips_relabel_are_still_widened_by_the_candidates_not_told_apart(monkeypatch):
    """The flips hand back relabelled copies of the metallic and base-colour picks; the widening for the candidates
    the views did not tell apart must still find them as judged (it once looked for the copies, and no joint fit's
    metallic or base colour was ever widened). Every comparison is counted as not told apart here, so that the
    widening's plumbing is what is tested, not how close this scene's candidates come."""
    import fitting.select as select

    scene, colour = _two_colour_dielectric()
    problem = Problem.build(make_config(scene, ["base_color", "metallic"], res=24, views=4, iterations=1))
    keys = {fp.name: fp.key for fp in problem.fitted}
    rng = np.random.default_rng(2)
    answers = {keys["metallic"]: np.clip(rng.normal(0.05, 0.03, (8, 8, 1)), 0.0, 1.0),
               keys["base_color"]: np.clip(colour + rng.normal(0.0, 0.02, colour.shape), 0.0, 1.0)}
    sigma = {key: np.full(value.shape, 0.02) for key, value in answers.items()}
    monkeypatch.setattr(select, "TOLD_APART", 1e12)
    _, report, sigmas, _ = select.select_models(problem, answers, sigma, 16)
    assert "flips" in report["metallic"], "the flips judged this pair (and relabelled its picks)"
    for name in ("metallic", "base_color"):
        assert report[name].get("not_told_apart"), (name, report[name])
        assert np.all(sigmas[keys[name]] >= 0.02 - 1e-9)
        assert np.any(sigmas[keys[name]] > 0.02 + 1e-6)
