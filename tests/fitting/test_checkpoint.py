"""Nothing lost, nothing mixed: one atomic checkpoint, checked on load; a locked output folder; strict reports."""
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import materials  # noqa: F401

from fit_fixtures import make_config, map_config, sphere_scene
from fitting import FitError, fit
from fitting.state import CHECKPOINT_NAME, read_checkpoint, write_checkpoint


def _interrupted(tmp_path, steps=3, **options):
    out = tmp_path / "out"
    result = fit(map_config(**options), out, stop_after=steps)
    assert result.status == "interrupted"
    return out


def test_the_checkpoint_is_one_file_and_resumes_to_the_uninterrupted_answer(tmp_path):
    whole = fit(map_config(), tmp_path / "whole")
    out = _interrupted(tmp_path)
    files = sorted(p.name for p in (out / "checkpoint").iterdir())
    assert files == [CHECKPOINT_NAME], f"one checkpoint file, no temporary left behind: {files}"
    resumed = fit(map_config(), out, resume=True)
    assert np.max(np.abs(resumed.maps["roughness"] - whole.maps["roughness"])) < 1e-3


def test_a_fit_without_its_analysis_is_analysed_by_a_resume_as_if_it_had_run_straight(tmp_path):
    # fit.analysis = false: the optimiser's maps, no sigma, no model, one warning saying so; the budget-like key
    # may change on resume, and the finished fit's analysis is then the one an uninterrupted fit makes.
    whole = fit(map_config(), tmp_path / "whole")
    out = tmp_path / "out"
    bare = fit(map_config(analysis=False), out)
    entry = bare.report["params"]["roughness"]
    assert "model" not in entry and "sigma_median" not in entry
    assert not (out / "uncertainty").exists()
    assert any("fit.analysis = false" in w for w in bare.report["warnings"])
    # Only the analysis is skipped: the held-out views are still scored and the side-by-side renders written.
    assert bare.report["held_out_psnr"] and (out / "renders" / "view_00.png").exists()
    analysed = fit(map_config(), out, resume=True)
    assert analysed.report["iterations"] == whole.report["iterations"], "the resume made no further steps"
    assert (out / "uncertainty" / "roughness.exr").exists()
    mine, straight = analysed.report["params"]["roughness"], whole.report["params"]["roughness"]
    assert mine["model"] == straight["model"]
    for key in ("sigma_median", "calibration"):
        assert mine[key] == pytest.approx(straight[key], rel=1e-3, abs=1e-6), key
    assert np.max(np.abs(analysed.maps["roughness"] - whole.maps["roughness"])) < 1e-3


def test_an_analysis_that_fails_keeps_the_fits_maps_and_logs_where_it_failed(tmp_path, monkeypatch):
    # A bug in the uncertainty must cost the sigma, not the fit: the maps are written, the report says in one line
    # what is missing and where the traceback is.
    import fitting.optimize

    def broken(*args, **kwargs):
        raise ValueError("a bug in the analysis")

    monkeypatch.setattr(fitting.optimize, "texel_uncertainty", broken)
    out = tmp_path / "out"
    result = fit(map_config(), out)
    assert result.status == "completed"
    line = next(w for w in result.report["warnings"] if "model selection failed" in w)
    assert "a bug in the analysis" in line and str(out / "errors.log") in line
    assert result.report["analysis_error"] == line, "the failure in its own field too, for a script to read"
    assert "Traceback" in (out / "errors.log").read_text()
    assert (out / "maps" / "roughness.exr").exists() and not (out / "uncertainty").exists()


def _emissive_quad(folder):
    """A glTF quad whose roughness is a texture and which emits through a texture (as WaterBottle does)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "scenes"))
    from gltf_fixtures import png_bytes, quad, write_gltf

    doc, blob = quad()
    doc["meshes"][0]["primitives"][0]["material"] = 0
    orm = np.zeros((8, 8, 3), np.uint8)
    orm[..., 0], orm[..., 1] = 255, np.where(np.arange(8)[None, :] < 4, 60, 200)
    glow = np.full((8, 8, 3), 20, np.uint8)
    doc["images"] = [{"uri": "orm.png"}, {"uri": "glow.png"}]
    doc["textures"] = [{"source": 0}, {"source": 1}]
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.6, 0.4, 1.0],
                                                  "metallicRoughnessTexture": {"index": 0}},
                         "emissiveFactor": [1.0, 1.0, 1.0], "emissiveTexture": {"index": 1}}]
    folder.mkdir(parents=True, exist_ok=True)
    return write_gltf(folder, doc, blob, files={"orm.png": png_bytes(orm), "glow.png": png_bytes(glow)})


def test_a_gltf_model_that_emits_through_a_texture_resumes_to_the_uninterrupted_answer(tmp_path):
    """Its frozen step could not be recorded before the scene had been rendered once, and a resumed fit renders
    nothing before its first step (it reads its targets from the folder): ``--resume`` failed there."""
    from fitting import config_from_dict

    model = _emissive_quad(tmp_path / "model")
    table = {"scene": {"gltf": str(model), "environment": "sky", "max_depth": 2},
             "target": {"views": 2, "held_out": 1, "resolution": 16, "spp": 8, "elevation": [20, 50]},
             "fit": {"params": ["roughness"], "iterations": 6, "spp": 1, "progress": False, "checkpoint_every": 2,
                     "start_resolution": 4, "max_resolution": 8}}
    whole = fit(config_from_dict(table), tmp_path / "whole")
    out = tmp_path / "out"
    assert fit(config_from_dict(table), out, stop_after=3).status == "interrupted"
    resumed = fit(config_from_dict(table), out, resume=True)
    assert resumed.status == "completed" and resumed.report["step"] == "frozen"
    assert np.max(np.abs(resumed.maps["roughness"] - whole.maps["roughness"])) < 1e-3


def test_a_torn_or_mismatched_checkpoint_is_refused_in_one_line(tmp_path):
    out = _interrupted(tmp_path, steps=5)  # past the 4 -> 8 ladder switch (at half of 8 steps)
    folder = out / "checkpoint"
    meta, arrays = read_checkpoint(folder)
    key = "ball.bsdf.roughness.data"
    assert meta["levels"][key] == 1 and arrays[f"latent::{key}"].shape == (8, 8, 1)
    # Arrays of one step with the bookkeeping of another: a coarse latent while the meta says level 1.
    torn = dict(arrays)
    torn[f"latent::{key}"] = np.zeros((4, 4, 1), np.float32)
    write_checkpoint(folder, {k: v for k, v in meta.items() if k != "format"}, torn)
    with pytest.raises(FitError, match=r"state.npz: roughness's latent has shape \(4, 4, 1\), but its level 1"):
        fit(map_config(), out, resume=True)
    # A truncated file and an empty one.
    good = dict(arrays)
    write_checkpoint(folder, {k: v for k, v in meta.items() if k != "format"}, good)
    data = (folder / CHECKPOINT_NAME).read_bytes()
    (folder / CHECKPOINT_NAME).write_bytes(data[: len(data) // 2])
    with pytest.raises(FitError, match=r"state.npz: damaged checkpoint"):
        fit(map_config(), out, resume=True)
    (folder / CHECKPOINT_NAME).write_bytes(b"")
    with pytest.raises(FitError, match=r"state.npz: damaged checkpoint"):
        fit(map_config(), out, resume=True)
    # A checkpoint whose meta lacks an entry.
    write_checkpoint(folder, {k: v for k, v in meta.items() if k not in ("format", "levels")}, good)
    with pytest.raises(FitError, match=r"no 'levels'"):
        fit(map_config(), out, resume=True)


def test_a_resume_refuses_targets_that_are_not_the_checkpoints(tmp_path):
    from scenes.images import read_image, write_image

    out = _interrupted(tmp_path)
    target = out / "targets" / "view_000.exr"
    write_image(target, read_image(target, "linear") * 1.5)
    with pytest.raises(FitError, match="targets differ from those the checkpoint was made with"):
        fit(map_config(), out, resume=True)


def test_a_failed_config_leaves_the_folder_as_it_was(tmp_path):
    """A typo in a second config must not rewrite the targets of the interrupted fit in the same folder."""
    from fitting import ConfigError

    out = _interrupted(tmp_path)
    before = {p: p.read_bytes() for p in (out / "targets").iterdir()}
    bad = make_config(sphere_scene(0.3), ["roughnes"], iterations=2)
    with pytest.raises((ConfigError, FitError)):
        fit(bad, out, overwrite=True)
    assert {p: p.read_bytes() for p in (out / "targets").iterdir()} == before
    resumed = fit(map_config(), out, resume=True)
    assert resumed.status == "completed"


def test_a_fresh_fit_does_not_replace_a_checkpoint_silently(tmp_path):
    out = _interrupted(tmp_path)
    with pytest.raises(FitError, match="--resume, or start again with --overwrite"):
        fit(map_config(), out)
    assert fit(map_config(iterations=2), out, overwrite=True).status == "completed"


def test_a_second_fit_into_a_locked_folder_is_refused_and_a_killed_one_leaves_no_lock(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    holder = textwrap.dedent(f"""
        import fcntl, os, sys, time
        handle = open({str(out / '.pbrfit.lock')!r}, 'a+')
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        handle.write(str(os.getpid())); handle.flush()
        print('locked', flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(FitError, match=rf"another fit is writing to this folder \(pid {proc.pid}\)"):
            fit(map_config(iterations=2), out)
    finally:
        proc.kill()
        proc.wait()
    assert fit(map_config(iterations=2), out).status == "completed", "the kernel dropped the dead process's lock"


def test_skipped_steps_do_not_skip_checkpoints(tmp_path):
    """A NaN step at a checkpoint boundary is still followed by that checkpoint (every 2 steps here)."""
    def inject(step, grads):
        return {k: g * np.nan for k, g in grads.items()} if step == 1 else grads

    out = tmp_path / "out"
    result = fit(map_config(iterations=6), out, grad_hook=inject, stop_after=2)
    assert result.status == "interrupted"
    meta, _ = read_checkpoint(out / "checkpoint")
    assert meta["state"]["step"] == 2 and meta["state"]["skipped_at"] == [1]


def test_the_report_is_strict_json_even_without_a_truth(tmp_path):
    """No NaN or Infinity in report.json (Python's json would write them; other readers refuse them)."""
    out = tmp_path / "out"
    fit(make_config(sphere_scene(0.3), ["roughness"], iterations=2), out)

    def refuse(name):
        raise ValueError(f"{name} in report.json")

    json.loads((out / "report.json").read_text(), parse_constant=refuse)


def test_the_divergence_guard_ignores_one_lucky_near_zero_loss():
    """A single near-zero loss among noisy ones must not become the reference that stops a healthy fit."""
    from types import SimpleNamespace

    from fitting.optimize import FitRun, _Stop
    from fitting.state import FitState

    run = FitRun.__new__(FitRun)
    run.settings = SimpleNamespace(divergence_factor=20.0)
    run.state = FitState()
    run.latents = SimpleNamespace(snapshot=lambda: {})
    rng = np.random.default_rng(0)
    losses = list(1e-3 * rng.uniform(0.5, 1.5, 120))
    losses[30] = 3e-7
    for i, loss in enumerate(losses):
        run.state.step = i + 1
        run.state.history.append({"loss": loss, "relative_loss": loss})
        run._guard_divergence()  # must not raise
    for i in range(60):
        run.state.step += 1
        run.state.history.append({"loss": 0.1, "relative_loss": 0.1})
        try:
            run._guard_divergence()
        except _Stop as stop:
            assert stop.status == "diverged" and "running median" in stop.message
            break
    else:
        pytest.fail("a loss 100x above its running median's best must stop the fit")


def test_a_failure_late_in_a_run_keeps_the_best_maps_and_a_final_report(tmp_path):
    def explode(step, grads):
        if step == 4:
            raise RuntimeError("a render failed")
        return grads

    out = tmp_path / "out"
    result = fit(map_config(), out, grad_hook=explode)
    assert result.status == "failed" and "failed at step 4 (RuntimeError: a render failed)" in result.message
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "failed" and report["final"]
    assert (out / "maps" / "roughness.exr").is_file() and (out / "errors.log").is_file()
    assert np.all(np.isfinite(result.maps["roughness"]))


def test_a_ctrl_c_that_drjit_wraps_in_a_runtime_error_is_an_interruption(tmp_path):
    def wrapped_interrupt(step, grads):
        if step == 2:
            raise RuntimeError("drjit.while_loop(): KeyboardInterrupt")
        return grads

    result = fit(map_config(), tmp_path / "out", grad_hook=wrapped_interrupt)
    assert result.status == "interrupted" and "--resume" in result.message


def test_a_second_ctrl_c_during_a_checkpoint_waits_for_it(tmp_path, monkeypatch):
    """SIGINT arriving while the checkpoint is written: the write completes, then the fit stops as interrupted."""
    import signal

    import fitting.optimize as optimize

    real = optimize.write_checkpoint
    calls = []

    def write_and_get_interrupted(folder, meta, arrays):
        calls.append(meta["state"]["step"])
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # delivered while the write is under way
        real(folder, meta, arrays)

    monkeypatch.setattr(optimize, "write_checkpoint", write_and_get_interrupted)
    out = tmp_path / "out"
    result = fit(map_config(), out)
    assert result.status == "interrupted" and calls[0] == 2
    meta, _ = read_checkpoint(out / "checkpoint")
    assert meta["state"]["step"] == 2, "the checkpoint of the step being saved is whole"
    assert fit(map_config(), out, resume=True).status == "completed"


def test_the_command_says_a_checkpoint_is_kept_when_interrupted_early(tmp_path, capsys, monkeypatch):
    from fitting import cli

    out = _interrupted(tmp_path)
    config = tmp_path / "fit.toml"
    config.write_text("[scene]\npreset = \"pbr_spheres\"\n[fit]\nparams = [\"roughness\"]\n")

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("fitting.fit", interrupt)
    assert cli.run_fit_command(config, out, resume=True) == 130
    err = capsys.readouterr().err
    assert "state.npz is kept as it was; continue with --resume" in err and "nothing saved" not in err


def _refuse_to_compile(message):
    def warm_up(self, attempts=1):
        raise RuntimeError(message)
    return warm_up


def test_a_failure_while_the_kernels_compile_is_one_line_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    from fitting.optimize import FitRun

    out = _interrupted(tmp_path)
    checkpoint = (out / "checkpoint" / CHECKPOINT_NAME).read_bytes()
    monkeypatch.setattr(FitRun, "warm_up", _refuse_to_compile("jit_malloc(): out of memory!\n  (while compiling)"))
    with pytest.raises(FitError) as caught:
        fit(map_config(), out, resume=True)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(str(out))
    assert ("failed while its kernels compiled (RuntimeError: jit_malloc(): out of memory! (while compiling)); "
            "nothing was fitted; details in") in message
    assert "Traceback" in (out / "errors.log").read_text()
    assert (out / "checkpoint" / CHECKPOINT_NAME).read_bytes() == checkpoint, "the checkpoint is kept as it was"


def test_a_ctrl_c_that_drjit_wraps_while_the_kernels_compile_is_an_interruption(tmp_path, monkeypatch):
    from fitting.optimize import FitRun

    monkeypatch.setattr(FitRun, "warm_up", _refuse_to_compile("drjit.while_loop(): KeyboardInterrupt"))
    with pytest.raises(KeyboardInterrupt):
        fit(map_config(), tmp_path / "out")


def test_open_fit_reads_a_finished_fit_as_its_checkpoint_left_it_and_writes_nothing(tmp_path):
    """``open_fit``: the fit's step, targets and optimiser answers back from its folder, no step made, no file
    touched; a folder without a checkpoint, or one of another config, is named in one ``FitError``."""
    from fitting import open_fit

    out = tmp_path / "out"
    stopped = fit(map_config(), out, stop_after=4)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    run = open_fit(map_config(), out)
    assert run.state.step == 4 and not run.done()
    assert run.problem.digest == read_checkpoint(out / "checkpoint")[0]["targets"]
    fp = run.problem.fitted[0]
    np.testing.assert_allclose(run.answers()[fp.key], stopped.maps["roughness"], atol=1e-6)
    after = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert after == before, "opening a fit writes nothing"
    with pytest.raises(FitError, match="nothing to resume"):
        open_fit(map_config(), tmp_path / "empty")
    with pytest.raises(FitError, match="config changed"):
        open_fit(map_config(lr=0.5), out)
