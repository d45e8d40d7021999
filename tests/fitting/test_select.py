"""Model selection's candidates (fitting/select.py): a relief beside the maps under it (``relief_partners``;
fitting/params.py: ``surface_of``), and a constant on its range's end (``at_range_end``)."""
import numpy as np
import pytest

import materials  # noqa: F401

from fit_fixtures import make_config, sphere_scene
from fitting import config_from_dict, fit, optimize, select
from fitting.params import surface_of
from fitting.problem import Problem
from fitting.resample import resize
from fitting.uncertainty import TELL_APART, warning_for


def test_a_nested_bsdf_is_of_its_wrappers_surface():
    keys = ["plane.bsdf.height.data", "plane.bsdf.bsdf.reflectance.data", "plane_2.bsdf.roughness.data"]
    assert surface_of(keys[1], keys) == "plane.bsdf"
    assert surface_of(keys[0], keys) == "plane.bsdf"
    assert surface_of(keys[2], keys) == "plane_2.bsdf", "a name that starts like another is not nested in it"
    assert surface_of(keys[1], keys[1:]) == "plane.bsdf.bsdf", "no wrapper fitted: its own material"


def _relief_problem(preset: str, params: list):
    return Problem.build(config_from_dict({
        "scene": {"preset": preset, "options": {"lighting": "photometric", "size": [16, 16]}, "max_depth": 2},
        "target": {"views": 2, "resolution": 16, "spp": 4, "held_out": 0, "placement": "upper", "up": [0, 0, 1],
                   "elevation": [55, 85], "distance": 1.6},
        "fit": {"params": params, "progress": False, "start_resolution": 8, "max_resolution": 8}}))


@pytest.mark.parametrize("preset, relief", [("bump", "height"), ("normal_map", "normals")])
def test_a_height_or_a_normal_map_trades_with_the_maps_of_its_surface_only(preset, relief):
    """The parameters a plugin declares to move only the shading normal (``Fittable.relief``) have as partners the
    fitted maps of the BSDF they wrap; nothing else has partners."""
    problem = _relief_problem(preset, [relief, "reflectance"])
    by_name = {fp.name: fp for fp in problem.fitted}
    assert [q.name for q in select.relief_partners(problem, by_name[relief])] == ["reflectance"]
    assert select.relief_partners(problem, by_name["reflectance"]) == [], "an albedo is no relief"
    alone = _relief_problem(preset, [relief])
    assert select.relief_partners(alone, alone.fitted[0]) == []


def _bump_plane(params):
    """The bump preset's plane under its red, green and blue lights, with a smooth relief (two sine periods), as
    the fit's problem; and its answers: the truth, the relief's amplitude to be scaled."""
    y, x = np.mgrid[0:32, 0:32] / 32.0
    relief = (0.5 + 0.25 * np.sin(4 * np.pi * x) * np.cos(4 * np.pi * y)).astype(np.float32)
    problem = Problem.build(config_from_dict({
        "scene": {"preset": "bump", "options": {"lighting": "photometric", "height": relief}, "max_depth": 2},
        "target": {"views": 4, "resolution": 64, "spp": 32, "held_out": 1, "placement": "upper", "up": [0, 0, 1],
                   "elevation": [55, 85], "distance": 1.6},
        "fit": {"params": params, "progress": False, "seed": 3, "start_resolution": 16, "max_resolution": 32}}))
    truths = {}
    for fp in problem.fitted:
        shape = fp.shape_at(len(fp.levels) - 1)
        truths[fp.key] = resize(np.asarray(fp.truth, np.float64), shape[:2]).reshape(shape)
    return problem, truths


def _height_report(problem, truths, amplitude: float) -> dict:
    answers = dict(truths)
    height = next(fp for fp in problem.fitted if fp.name == "height")
    relief = truths[height.key]
    answers[height.key] = relief.mean() + amplitude * (relief - relief.mean())
    sigma = {key: np.full(value.shape, 0.05) for key, value in answers.items()}
    _, report, _, _ = select.select_models(problem, answers, sigma, 16)
    return report["height"], report["reflectance"] if "reflectance" in report else None


@pytest.fixture(scope="module")
def joint():
    return _bump_plane(["height", "reflectance"])


def test_a_relief_the_renders_prefer_only_a_little_is_kept_at_the_start_beside_a_fitted_albedo(joint, monkeypatch):
    """A tenth of the truth's relief renders better than the flat plane by about 2 % of the loss: with the
    reflectance fitted too, an albedo could take up that shading, so the height stays flat and says why; the same
    relief with the reflectance known, or with the rule turned off, is a map."""
    problem, truths = joint
    weak, reflectance = _height_report(problem, truths, 0.1)
    assert weak["evidence"]["held"] > min(v for k, v in weak["evidence"].items() if k != "held"), \
        "the renders do prefer the relief"
    assert weak["model"] == "held" and weak["traded_with"] == ["reflectance"], weak
    assert "kept at its start" in weak["note"]
    height = next(fp for fp in problem.fitted if fp.name == "height")
    assert warning_for(height, weak).endswith(TELL_APART)
    # The reflectance's candidates were judged with the height held: its incumbent's loss is that configuration's.
    assert reflectance["evidence"]["map"] == pytest.approx(weak["evidence"]["held"], rel=1e-9)
    assert reflectance["evidence"]["map"] != pytest.approx(weak["evidence"]["map"], rel=1e-6)

    alone, _ = _height_report(*_bump_plane(["height"]), 0.1)
    assert alone["model"] == "map" and "traded_with" not in alone, alone
    monkeypatch.setattr(select, "RELIEF_PARTNERS", False)
    assert _height_report(problem, truths, 0.1)[0]["model"] == "map"


def test_a_relief_the_renders_prefer_decisively_stays_a_map_beside_a_fitted_albedo(joint):
    problem, truths = joint
    full, _ = _height_report(problem, truths, 1.0)
    best = min(v for k, v in full["evidence"].items() if k != "held")
    assert full["evidence"]["held"] - best > select.OVERRULE_MARGIN * best, full
    assert full["model"] == "map" and full["traded_with"] == ["reflectance"], full
    assert "prefer its relief to its start" in full["note"]
    warning = warning_for(next(fp for fp in problem.fitted if fp.name == "height"), full)
    assert warning is None or "kept at its start" not in warning


def test_a_value_within_two_sigma_of_its_ranges_end_is_offered_on_the_end():
    # Per channel: 0.995 +- 0.014 reaches 1, 3e-5 +- 0.0017 reaches 0, 0.5 +- 0.01 stays where it is.
    on_end = select.at_range_end(np.array([0.995, 3e-5, 0.5]), np.array([0.014, 0.0017, 0.01]), 0.0, 1.0)
    assert on_end.tolist() == [1.0, 0.0, 0.5]
    assert select.at_range_end(np.array([0.9]), np.array([0.04]), 0.0, 1.0) is None, "2.5 sigma from 1: not offered"
    # A sigma wide enough to reach both ends puts the value on the nearer one; a narrowed range has its own ends.
    assert select.at_range_end(np.array([0.4]), np.array([0.3]), 0.0, 1.0).tolist() == [0.0]
    assert select.at_range_end(np.array([0.88]), np.array([0.02]), 0.1, 0.9).tolist() == [0.9]
    assert select.at_range_end(np.array([1.0]), np.array([0.01]), 0.0, 1.0) is None, "already on it (a clamp)"


def test_a_constant_on_its_ranges_end_is_judged_by_the_renders_and_kept_exactly_there(monkeypatch):
    """A gold sphere's metallic is 1, which the sigmoid that keeps a fitted value inside its range only approaches:
    the value on the end is a candidate of its own, and the renders prefer it to the fitted 0.98 or so. (The
    Gauss-Newton polish before the selection puts this one on the end itself: off here, so that the candidate is
    what brings it there.)"""
    monkeypatch.setattr(optimize, "POLISH", False)
    result = fit(make_config(sphere_scene(0.3), ["metallic"], res=24, views=4, iterations=150, spp=4))
    p = result.report["params"]["metallic"]
    end = f"constant: {select.AT_END}"
    assert end in p["evidence"] and p["evidence"][end] <= p["evidence"]["constant"], p["evidence"]
    assert result.maps["metallic"].ravel().tolist() == [1.0] and p["rmse_seen"] == 0.0
    assert p["model"] == "constant" and p["calibration"] == 1.0


@pytest.fixture(scope="module")
def relief_alone():
    return _bump_plane(["height"])


def test_a_choice_the_views_prefer_to_its_start_by_less_than_two_standard_errors_is_kept_at_the_start(
        relief_alone, monkeypatch):
    """A fortieth of the truth's relief: the candidates' turn prefers a map to the flat start, but by less than
    ``START_SIGMAS`` standard errors once judged against the start after the refit; the start is kept, the report
    and the warning say why, and its sigma covers the map it did not take. With the check off, the map."""
    problem, truths = relief_alone
    report, _ = _height_report(problem, truths, 0.025)
    check = report["start_check"]
    assert min(v for k, v in report["evidence"].items() if k != "held") < report["evidence"]["held"], \
        "the candidates' turn chose a relief"
    assert 0.0 < check["start_loss"] - check["loss"] <= select.START_SIGMAS * check["standard_error"], check
    assert check["kept"] == "start" and report["model"] == "held", report
    assert "kept at its start" in report["note"] and check["choice"] in report["note"]
    height = problem.fitted[0]
    assert "kept at its start" in warning_for(height, report)
    assert check["choice"] in report["not_told_apart"], "the sigma covers the model the check set aside"

    monkeypatch.setattr(select, "START_CHECK", False)
    off, _ = _height_report(problem, truths, 0.025)
    assert off["model"] == "map" and "start_check" not in off, off


def test_a_choice_the_views_prefer_decisively_leaves_its_start(relief_alone, monkeypatch):
    problem, truths = relief_alone
    report, _ = _height_report(problem, truths, 0.1)
    check = report["start_check"]
    margin = (check["start_loss"] - check["loss"]) / check["standard_error"]
    assert margin > select.START_SIGMAS and check["kept"] == "choice" and report["model"] == "map", report
    assert "note" not in report
    # The threshold is the rule's: asked for more standard errors than the views give, the start is kept.
    monkeypatch.setattr(select, "START_SIGMAS", margin + 1.0)
    assert _height_report(problem, truths, 0.1)[0]["model"] == "held"
