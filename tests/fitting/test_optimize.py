"""The fitting loop on tiny scenes: gradient of the whole loss, recovery, resume, guards, coverage."""
import json

import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

from fitting import FitError, config_from_dict, fit
from fitting import losses
from fitting.views import splat_counts, uv_observations
from scenes.images import bitmap_texture

from fit_fixtures import make_config, map_config, sphere_scene, stripes  # noqa: E402


def test_whole_loss_gradient_matches_finite_differences():
    """d loss / d latent by Dr.Jit (render, L2, the sigmoid's chain rule) against central differences."""
    import drjit as dr
    from fitting.latents import Latents
    from fitting.problem import Problem
    from fitting.step import render_loss

    config = make_config(sphere_scene(0.25, "roughconductor"), ["alpha"], res=16, views=2,
                         init={"alpha": 0.45})
    problem = Problem.build(config)
    fp = problem.fitted[0]
    assert fp.kind == "constant"
    latents = Latents(problem.fitted, 0.8, 0.99)
    latents.set_physical(fp, problem.start_value(fp), 0)
    x0 = np.asarray(latents.latent(fp.key).numpy(), np.float64)

    def loss_and_grad(spp, seed):
        loss = render_loss(problem, latents, [0, 1], spp, seed, 0, losses.l2)
        grad = float(dr.grad(latents.latent(fp.key)).numpy().ravel()[0])
        latents.clear_gradients()
        return float(loss[0]), grad

    ad = np.mean([loss_and_grad(128, s)[1] for s in range(4)])
    h = 0.05
    latents.set_latent(fp.key, x0 + h)
    up = loss_and_grad(512, 11)[0]
    latents.set_latent(fp.key, x0 - h)
    down = loss_and_grad(512, 11)[0]
    fd = (up - down) / (2 * h)
    assert ad > 0, "alpha starts above the truth: the loss must grow with it"
    assert abs(ad - fd) < 0.15 * abs(fd), f"AD gradient {ad:.4g} vs finite differences {fd:.4g}"


def test_constant_roughness_is_recovered():
    config = make_config(sphere_scene(0.3), ["roughness"], res=20, views=4, iterations=40, spp=8,
                         views_per_step=4, init={"roughness": 0.6})
    result = fit(config)
    value = float(result.maps["roughness"].ravel()[0])
    assert result.status == "completed"
    assert abs(value - 0.3) < 0.02, f"fitted roughness {value:.3f}, truth 0.3"
    err = result.report["params"]["roughness"]
    assert err["rmse_seen"] < 0.02 and err["rmse_initial"] > 0.25


def test_resume_after_interruption_equals_uninterrupted(tmp_path):
    def cfg():
        return make_config(sphere_scene(stripes()), ["roughness"], iterations=8, start_resolution=4,
                           max_resolution=8)

    whole = fit(cfg(), tmp_path / "whole")
    first = fit(cfg(), tmp_path / "split", stop_after=3)
    assert first.status == "interrupted" and "--resume" in first.message
    from fitting.state import read_checkpoint

    meta, _ = read_checkpoint(tmp_path / "split" / "checkpoint")
    assert meta["state"]["step"] == 3
    second = fit(cfg(), tmp_path / "split", resume=True)
    assert second.status == "completed" and second.report["iterations"] == 8
    a, b = whole.maps["roughness"], second.maps["roughness"]
    assert a.shape == b.shape == (8, 8, 1)
    assert np.max(np.abs(a - b)) < 1e-3, f"resumed fit differs by {np.max(np.abs(a - b)):.2e}"
    la = [h["loss"] for h in whole.report["history"]]
    lb = [h["loss"] for h in second.report["history"]]
    assert len(la) == len(lb) == 8 and np.allclose(la, lb, rtol=1e-3)
    for name in ("maps/roughness.exr", "maps/roughness.png", "coverage.exr", "report.json", "loss.png",
                 "renders/view_00.png", "index.html"):
        assert (tmp_path / "split" / name).is_file(), f"{name} not written"


def test_resume_needs_a_checkpoint_and_the_same_config(tmp_path):
    with pytest.raises(FitError, match="nothing to resume"):
        fit(make_config(sphere_scene(0.3), ["roughness"], iterations=2), tmp_path / "none", resume=True)
    fit(make_config(sphere_scene(0.3), ["roughness"], iterations=2), tmp_path / "a", stop_after=1)
    with pytest.raises(FitError, match=r"config changed.*fit.lr"):
        fit(make_config(sphere_scene(0.3), ["roughness"], iterations=2, lr=0.01), tmp_path / "a", resume=True)


def test_guard_skips_a_nan_step_and_lowers_the_rate():
    def inject(step, grads):
        return {k: g * np.nan for k, g in grads.items()} if step == 2 else grads

    result = fit(make_config(sphere_scene(0.3), ["roughness"], iterations=5), grad_hook=inject)
    assert result.status == "completed"
    assert result.report["skipped_steps"] == 1 and result.report["skipped_at"] == [2]
    assert result.report["lr_scale"] == 0.5
    assert np.all(np.isfinite(result.maps["roughness"]))


def test_guard_stops_a_fit_that_keeps_failing_and_keeps_the_best(tmp_path):
    def inject(step, grads):
        return {k: np.full_like(g, np.inf) for k, g in grads.items()} if step >= 3 else grads

    result = fit(make_config(sphere_scene(0.3), ["roughness"], iterations=20, max_skipped=3),
                 tmp_path / "out", grad_hook=inject)
    assert result.status == "diverged"
    assert "3 steps in a row had a non-finite" in result.message
    assert np.all(np.isfinite(result.maps["roughness"]))
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["status"] == "diverged" and report["skipped_steps"] == 3


def test_coverage_sees_the_front_half_of_a_sphere():
    scene = mi.load_dict({"type": "scene", "ball": {"type": "sphere", "bsdf": {"type": "diffuse"}}})
    from fitting.views import make_sensor

    sensor = make_sensor([0, 0, 4], [0, 0, 0], [0, 1, 0], 40, 48, 48)
    uv = uv_observations(scene, [sensor], list(scene.shapes()))
    counts = splat_counts(uv, (16, 32))
    seen = np.mean(counts > 0)
    assert 0.3 < seen < 0.6, f"one view sees about half the sphere's texels, got {seen:.2f}"
    # The sphere's disc: angular radius asin(1/4), in pixels against the half-width tan(20 deg) = 24 px.
    disc = 24 * np.tan(np.arcsin(0.25)) / np.tan(np.radians(20))
    assert len(uv) == pytest.approx(np.pi * disc ** 2, rel=0.05), "one observation per pixel on the sphere"


def _photographs(folder, roughness=0.3, count=5, res=20):
    """Renders of the sphere saved as EXR files with a cameras.json, as a user's photographs would come."""
    from fitting.views import make_sensor, procedural_environment
    from scenes.images import write_image

    scene = mi.load_dict({"type": "scene", "integrator": {"type": "prb", "max_depth": 2},
                          "sky": {"type": "envmap", "bitmap": mi.Bitmap(procedural_environment())},
                          **sphere_scene(roughness)})
    folder.mkdir(parents=True, exist_ok=True)
    views = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        origin = [4.0 * np.sin(angle), 1.2, 4.0 * np.cos(angle)]
        sensor = make_sensor(origin, [0, 0, 0], [0, 1, 0], 35, res, res)
        write_image(folder / f"v{i}.exr", np.asarray(mi.render(scene, sensor=sensor, spp=64, seed=i).numpy()))
        if i == 0:  # one camera given as a matrix, as exported by another tool
            m = mi.ScalarTransform4f().look_at(origin=origin, target=[0, 0, 0], up=[0, 1, 0]).matrix
            views.append({"image": "v0.exr", "to_world": np.asarray(m).tolist()})
        else:
            views.append({"image": f"v{i}.exr", "origin": origin, "target": [0, 0, 0], "up": [0, 1, 0]})
    (folder / "cameras.json").write_text(json.dumps({"fov": 35, "views": views, "held_out": ["v2.exr"]}))
    return folder


def images_config(folder, **fit_options):
    fit_table = {"params": ["roughness"], "iterations": 40, "spp": 8, "views_per_step": 4, "progress": False,
                 "seed": 1, "init": {"roughness": 0.6}}
    fit_table.update(fit_options)
    return config_from_dict({"scene": {"scene_dict": sphere_scene(0.6), "environment": "sky", "max_depth": 2},
                             "target": {"synthetic": False, "images": str(folder)}, "fit": fit_table})


def test_fit_from_images_on_disk_with_their_cameras(tmp_path):
    """The real-photograph path: EXR targets and cameras.json (matrix and look-at views, one held out)."""
    folder = _photographs(tmp_path / "photos")
    result = fit(images_config(folder), tmp_path / "out")
    value = float(result.maps["roughness"].ravel()[0])
    assert result.status == "completed"
    assert abs(value - 0.3) < 0.03, f"fitted roughness {value:.3f} from the images, truth 0.3"
    report = result.report
    assert report["views"] == 4 and report["held_out_views"] == 1
    assert report["held_out_psnr"]["held_000"] > 30
    assert "rmse_seen" not in report["params"]["roughness"], "no truth is known for photographs"


def test_images_path_errors_name_the_file(tmp_path):
    from scenes import AssetError

    folder = _photographs(tmp_path / "photos", count=3, res=8)
    (folder / "v1.exr").unlink()
    with pytest.raises(AssetError, match="v1.exr"):
        fit(images_config(folder))
    (folder / "cameras.json").write_text("{\"views\": [")
    with pytest.raises(AssetError, match=r"cameras.json.*invalid JSON"):
        fit(images_config(folder))
    (folder / "cameras.json").write_text(json.dumps({"views": [{"image": "v0.exr"}]}))
    with pytest.raises(AssetError, match=r"views\[0\] needs"):
        fit(images_config(folder))


def test_height_maps_step_linearly_and_other_maps_through_a_sigmoid():
    from fitting.problem import Problem

    scene = sphere_scene(stripes())
    scene["ball"]["bsdf"] = {"type": "bump", "height": bitmap_texture(stripes()[..., None], "linear", 1),
                             "bsdf": scene["ball"]["bsdf"]}
    config = make_config(scene, ["height", "roughness"], iterations=1)
    problem = Problem.build(config)
    mappings = {fp.name: fp.mapping.name for fp in problem.fitted}
    assert mappings == {"height": "clamp", "roughness": "sigmoid"}
    height = next(fp for fp in problem.fitted if fp.name == "height")
    assert height.companion_key == "ball.bsdf.scale", "bump declares its per-texel scale as the height's companion"
    assert height.companion_value(8) == pytest.approx(height.companion_base * 8 / 16)


def test_a_roughness_map_fit_lowers_its_error():
    config = make_config(sphere_scene(stripes()), ["roughness"], res=24, views=4, iterations=40, spp=8,
                         start_resolution=8, max_resolution=8, lr=0.1)
    result = fit(config)
    err = result.report["params"]["roughness"]
    assert result.status == "completed"
    assert err["rmse_seen"] < 0.7 * err["rmse_initial"], err
    assert 0 < err["resolved_fraction"] <= err["seen_fraction"] and "rmse_resolved" in err


def test_the_ladder_gives_the_finest_level_the_second_half():
    from fitting.resample import level_for

    levels = [8, 16, 32, 64]
    assert [level_for(p, levels) for p in (0.0, 0.2, 0.4, 0.5, 0.9)] == [0, 1, 2, 3, 3]
    assert level_for(0.3, [32]) == 0


def test_a_constant_fitted_into_a_texture_is_scored_against_every_texel():
    """The metric is one grid whatever the model: a constant's error is its distance to every seen texel of
    the truth, not to the truth's mean."""
    from fitting.problem import Problem

    truth = stripes()
    problem = Problem.build(make_config(sphere_scene(truth), ["roughness"], representation="constant"))
    fp = problem.fitted[0]
    assert fp.kind == "constant" and fp.metric_shape is not None
    mean = float(np.mean(truth))
    error = problem.map_errors({fp.key: np.array([mean])})["roughness"]
    seen = fp.metric_coverage > 0
    expected = np.sqrt(np.mean((fp.truth_metric[..., 0][seen] - mean) ** 2))
    assert error == pytest.approx(expected, rel=1e-6) and error > 0.15, error


def test_a_ladder_levels_compile_is_not_charged_to_the_budget(monkeypatch):
    """A new ladder level's kernels compile off the clock. Charged, a compile of several seconds (a cold kernel
    cache on a slow machine) pushed the progress past the next level's start during the step that paid for it:
    a 40-s TwoSidedPlane fit spent 20 s in four steps and ran each level for one step."""
    import time

    from fitting.optimize import FitRun

    original = FitRun.warm_up
    slow = {"calls": 0}

    def slow_warm_up(self, attempts=1):
        slow["calls"] += 1
        time.sleep(2.0)  # a compile as long as the whole budget: charged, it would end the fit
        return original(self, attempts)

    monkeypatch.setattr(FitRun, "warm_up", slow_warm_up)
    result = fit(map_config(iterations=100_000, seconds=2.0))
    report = result.report
    assert result.status == "completed"
    changes = report["level_changes"]
    assert [c["resolution"] for c in changes] == [8], changes
    assert slow["calls"] == 2, "one warm-up before the first step, one at the level change"
    assert report["seconds"] < 2.0 + 1.0, "the slow warm-ups were charged to the budget"
    assert report["iterations"] - changes[0]["step"] >= 3, "the finer level ran for a step only"
    assert report["compile_seconds"] > 0.0


def test_the_analysis_is_accounted_stage_by_stage():
    """``analysis_stages``: where the time after the budget went, stage by stage, in the analysis's order; the
    stages add up to the analysis's seconds (less what lies between them: reading the answers, the report)."""
    from fitting.progress import AnalysisStages

    result = fit(map_config(iterations=6))
    stages, total = result.report["analysis_stages"], result.report["analysis_seconds"]
    assert list(stages) == [name for name in AnalysisStages.NAMES if name in stages], stages
    assert {"uncertainty", "candidates", "refit", "flips"} <= set(stages), stages
    assert all(seconds >= 0 for seconds in stages.values())
    assert 0.9 * total <= sum(stages.values()) <= total + 1e-3, (stages, total)
