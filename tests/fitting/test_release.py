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
