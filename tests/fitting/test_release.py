"""The detail decay released for the budget's last share, and the views' choice between the decayed and the
released maps (fitting/release.py)."""
import numpy as np

import materials  # noqa: F401

from fit_fixtures import make_config, map_config, sphere_scene, stripes
from fitting import fit


def test_the_decay_is_released_for_the_budgets_last_share_and_the_decayed_maps_kept(tmp_path):
    from fitting.state import read_checkpoint

    result = fit(map_config(iterations=8), tmp_path / "a")  # the default: the last quarter released
    release = result.report["params"]["roughness"]["release"]
    # Released once the progress reached 1 - 0.25: at step 6 of 8.
    assert release["at_step"] == 6
    assert release["kept"] in ("released", "decayed")
    assert np.isfinite(release["loss_released"]) and np.isfinite(release["loss_decayed"])
    meta, arrays = read_checkpoint(tmp_path / "a" / "checkpoint")
    # The decayed branch is a whole set of latents (Adam's moments too), at the fit's level.
    decayed = arrays["decayed::latent::ball.bsdf.roughness.data"]
    assert decayed.shape == (8, 8, 1) and np.all(np.isfinite(decayed))
    assert arrays["decayed::adam_m::ball.bsdf.roughness.data"].size == decayed.size
    assert meta["decayed_level_steps"]["ball.bsdf.roughness.data"] >= 2
    never = fit(map_config(iterations=8, detail_release=0), tmp_path / "b")  # 0: never released
    assert "release" not in never.report["params"]["roughness"]
    assert not any(name.startswith("decayed::") for name in read_checkpoint(tmp_path / "b" / "checkpoint")[1])


def test_the_decayed_branch_is_the_fit_without_the_release_step_for_step():
    # With the decay released at step 12 of 16, the branch that keeps it goes on with the released fit's views
    # and seeds: its map at the end is the map of the same fit never released (what the views then compare).
    branch = {}

    def keep_branch(run):
        if run.decayed is not None:
            branch["map"] = run.decayed.estimate(run.problem.fitted[0].key)
            branch["released"] = run.answers()[run.problem.fitted[0].key]

    fit(map_config(iterations=16, detail_release=0.25, analysis=False), hooks=(keep_branch,))
    plain = fit(map_config(iterations=16, detail_release=0, analysis=False))
    assert np.max(np.abs(branch["map"] - plain.maps["roughness"])) < 1e-5
    # ... and the released map went its own way from there.
    assert np.max(np.abs(branch["released"] - plain.maps["roughness"])) > 1e-4


def test_a_resume_after_the_release_equals_the_uninterrupted_fit(tmp_path):
    whole = fit(map_config(iterations=8, detail_release=0.25), tmp_path / "whole")
    first = fit(map_config(iterations=8, detail_release=0.25), tmp_path / "split", stop_after=7)
    assert first.status == "interrupted"
    second = fit(map_config(iterations=8, detail_release=0.25), tmp_path / "split", resume=True)
    assert second.status == "completed"
    a, b = whole.maps["roughness"], second.maps["roughness"]
    assert np.max(np.abs(a - b)) < 1e-3, f"resumed fit differs by {np.max(np.abs(a - b)):.2e}"
    ra, rb = whole.report["params"]["roughness"]["release"], second.report["params"]["roughness"]["release"]
    assert ra["kept"] == rb["kept"] and ra["at_step"] == rb["at_step"] == 6
    assert np.isclose(ra["loss_released"], rb["loss_released"], rtol=1e-4)


def test_the_views_keep_the_released_map_only_where_it_renders_better():
    from fitting.problem import Problem
    from fitting.release import choose_released
    from fitting.resample import resize

    config = make_config(sphere_scene(stripes()), ["roughness"], res=24, views=3, start_resolution=8,
                         max_resolution=8)
    problem = Problem.build(config)
    fp = problem.fitted[0]
    truth = resize(np.asarray(fp.truth, np.float64).reshape(16, 16, 1), (8, 8))
    blurred = np.full_like(truth, float(truth.mean()))
    noisy = np.clip(truth + np.random.default_rng(0).normal(scale=0.3, size=truth.shape), 0.0, 1.0)

    def kept(released, decayed):
        answers, record = choose_released(problem, {fp.key: released}, {fp.key: decayed}, spp=16)
        assert np.array_equal(answers[fp.key], released if record["roughness"]["kept"] == "released" else decayed)
        return record["roughness"]["kept"]

    # The stripes the decay had taken, given back by the release: the views see them.
    assert kept(truth, blurred) == "released"
    # A release that walked: the decayed map stays.
    assert kept(noisy, truth) == "decayed"
    # The same map both ways: a tie keeps the decayed one.
    assert kept(truth, truth) == "decayed"


def test_the_version_not_kept_is_handed_on_where_the_views_did_not_tell_it_apart():
    """``other_versions``: the release's other version of a map, where its loss is within ``select.TOLD_APART``
    standard errors of the kept one's or below it (the decayed map kept on a tie, or beaten by less than the
    margin); none where the kept one renders better by more, and none with ``OTHER_VERSION_AMBIGUITY`` off."""
    from types import SimpleNamespace

    from fitting import release
    from fitting.select import TOLD_APART

    fp = SimpleNamespace(key="k", name="roughness")
    problem = SimpleNamespace(fitted=[fp])
    released, decayed = {"k": np.full((4, 4, 1), 0.4)}, {"k": np.full((4, 4, 1), 0.3)}

    def record(kept, loss_released, loss_decayed, error=0.01):
        return {"roughness": {"kept": kept, "loss_released": loss_released, "loss_decayed": loss_decayed,
                              "standard_error": error}}

    # The decayed map kept though the released one renders better by less than the margin: the released is one.
    found = release.other_versions(problem, released, decayed, record("decayed", 0.97, 1.0))
    assert list(found) == ["k"] and found["k"].label == "map: released"
    np.testing.assert_array_equal(found["k"].answer, released["k"])
    assert (found["k"].loss, found["k"].kept_loss, found["k"].error) == (0.97, 1.0, 0.01)
    # Worse by less than TOLD_APART standard errors: not told apart either.
    assert "k" in release.other_versions(problem, released, decayed, record("decayed", 1.0 + 0.9 * TOLD_APART * 0.01,
                                                                           1.0))
    # Worse by more: told apart, nothing handed on.
    assert release.other_versions(problem, released, decayed, record("decayed", 1.0 + 1.5 * TOLD_APART * 0.01,
                                                                     1.0)) == {}
    # The released map kept by two standard errors and the margin: the decayed one is told apart.
    assert release.other_versions(problem, released, decayed, record("released", 0.9, 1.0)) == {}
    saved = release.OTHER_VERSION_AMBIGUITY
    try:
        release.OTHER_VERSION_AMBIGUITY = False
        assert release.other_versions(problem, released, decayed, record("decayed", 0.97, 1.0)) == {}
    finally:
        release.OTHER_VERSION_AMBIGUITY = saved


def test_a_chosen_map_is_widened_by_its_other_version_and_only_by_the_versions_own_difference():
    """``select.release_comparison``: the other version, as a comparison with the map as judged its incumbent,
    widens the chosen map's sigma by the two versions' difference texel by texel; where the map's answer moved
    after it was judged (a region the flips relabelled), the difference is still the versions', not the flip's."""
    from dataclasses import replace

    from fitting.release import OtherVersion
    from fitting.select import Candidate, release_comparison, widen_for_ambiguity

    kept = np.full((4, 4, 1), 0.3)
    judged = Candidate("map", kept, np.full(kept.shape, 0.01), kept.size, resolution=(4, 4))
    version = kept.copy()
    version[:, 2:] = 0.35  # the released map differs on the right half
    other = OtherVersion(version, 0.999, 1.0, 0.002, "released")
    widened, labels = widen_for_ambiguity(judged, [release_comparison("k", judged, judged, other)], 1 / 12)
    assert labels == ["map: released"]
    np.testing.assert_allclose(widened.sigma[:, :2, 0], 0.01)
    np.testing.assert_allclose(widened.sigma[:, 2:, 0], np.hypot(0.01, 0.05))
    assert np.array_equal(widened.answer, kept), "the answer stays the kept version"
    # The top row relabelled after the judging: its answer moved by 0.5, its widening is still the versions' own.
    flipped_answer = kept.copy()
    flipped_answer[0] = 0.8
    pick = replace(judged, answer=flipped_answer)
    widened, _ = widen_for_ambiguity(pick, [release_comparison("k", pick, judged, other)], 1 / 12, judged)
    np.testing.assert_allclose(widened.sigma[0, 2:, 0], np.hypot(0.01, 0.05))
    np.testing.assert_allclose(widened.sigma[0, :2, 0], 0.01)


def test_through_the_selection_a_chosen_map_carries_its_other_version_in_its_sigma():
    """``select_models(other_versions=...)``: the stripes answered by their own map (which the views choose over
    every simpler model), with a released version the views did not tell apart: the map's sigma covers the
    versions' difference and the report names the version; without it, the sigma is the map's own."""
    from fitting import select
    from fitting.problem import Problem
    from fitting.release import OtherVersion
    from fitting.resample import resize

    config = make_config(sphere_scene(stripes()), ["roughness"], res=24, views=3, start_resolution=8,
                         max_resolution=8)
    problem = Problem.build(config)
    fp = problem.fitted[0]
    truth = resize(np.asarray(fp.truth, np.float64).reshape(16, 16, 1), (8, 8))
    answers, sigma = {fp.key: truth}, {fp.key: np.full(truth.shape, 0.01)}
    version = np.clip(truth + 0.04, 0.0, 1.0)
    other = {fp.key: OtherVersion(version, 1.0, 1.0, 1e-3, "released")}
    _, report, sigmas, terms = select.select_models(problem, answers, sigma, 16, other_versions=other)
    assert report["roughness"]["model"] == "map", report["roughness"]
    assert "map: released" in report["roughness"]["not_told_apart"]
    np.testing.assert_allclose(sigmas[fp.key], np.hypot(0.01, version - truth), rtol=1e-6)
    _, plain, plain_sigmas, _ = select.select_models(problem, answers, sigma, 16)
    assert "map: released" not in plain["roughness"].get("not_told_apart", [])
    assert np.all(plain_sigmas[fp.key] < sigmas[fp.key] - 0.03)


def test_the_model_built_from_a_map_is_matched_in_the_other_versions_candidates():
    """``select.same_model_of``: a coarser level, a region model or a constant picked from the map has its twin
    among the candidates built from the other version (same label and grid); the start, a refitted model and a
    value on its range's end are no map's (``built_from_map``), and have none."""
    from fitting.select import AT_END, Candidate, built_from_map, same_model_of

    def candidate(model, detail="", shape=(4, 4, 1), value=0.3):
        return Candidate(model, np.full(shape, value), np.full(shape, 0.01), 1, detail)

    others = [candidate("map"), candidate("map", "2x2, coarser", value=0.4), candidate("regions", "UV islands (2)",
              (8, 8, 1), 0.5), candidate("constant", value=0.6), candidate("held", value=0.5)]
    assert same_model_of(candidate("map", "2x2, coarser"), others) is others[1]
    assert same_model_of(candidate("regions", "UV islands (2)", (8, 8, 1)), others) is others[2]
    assert same_model_of(candidate("regions", "UV islands (2)", (4, 4, 1)), others) is None, "another grid"
    assert same_model_of(candidate("constant"), others) is others[3]
    assert same_model_of(candidate("regions", "base colour (4)", (8, 8, 1)), others) is None, "no such partition"
    for model in (candidate("map", "2x2, coarser"), candidate("regions", "UV islands (2)"), candidate("constant")):
        assert built_from_map(model)
    for model in (candidate("held"), candidate("regions", "UV islands (2), refitted"), candidate("constant", AT_END)):
        assert not built_from_map(model)


def test_through_the_selection_a_constant_built_from_the_map_carries_the_other_versions_constant():
    """``select_models(other_versions=...)`` where a simpler model than the map wins (a uniform roughness answered
    by one constant): the same constant built from the released version, which the views did not tell apart,
    widens its sigma by the two constants' difference, and the report names it; without it, the constant's own."""
    from fitting import select
    from fitting.problem import Problem
    from fitting.release import OtherVersion

    config = make_config(sphere_scene(np.full((16, 16), 0.4, np.float32)), ["roughness"], res=24, views=3,
                         start_resolution=8, max_resolution=8)
    problem = Problem.build(config)
    fp = problem.fitted[0]
    answer = np.full((8, 8, 1), 0.4)
    answers, sigma = {fp.key: answer}, {fp.key: np.full(answer.shape, 0.01)}
    constant_sigma = {fp.key: np.array([0.002])}
    version = answer + 0.03
    other = {fp.key: OtherVersion(version, 1.0, 1.0, 1e-3, "released")}
    _, report, sigmas, _ = select.select_models(problem, answers, sigma, 16, constant_sigma, other_versions=other)
    assert report["roughness"]["model"] == "constant", report["roughness"]
    assert "constant of the released map" in report["roughness"]["not_told_apart"]
    assert np.all(sigmas[fp.key] >= 0.03 - 1e-9)
    _, plain, plain_sigmas, _ = select.select_models(problem, answers, sigma, 16, constant_sigma)
    assert plain["roughness"]["model"] == "constant"
    assert "constant of the released map" not in plain["roughness"].get("not_told_apart", [])
    assert np.all(plain_sigmas[fp.key] < 0.02)
