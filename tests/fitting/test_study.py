"""``pbrfit study``: the study file's runs, real Dask clusters (local and external), failures, resume.

The fits are tiny (two PBR spheres, 16² views, a few steps) so that a whole
study takes seconds; what is tested is the engine around them.
"""
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fitting import study as studies
from fitting.study_charts import failures, pareto_front

ROOT = Path(__file__).resolve().parents[2]

TINY_FIT = """
[scene]
preset = "pbr_spheres"
options = {{ count = 2 }}
environment = "sky"
max_depth = 2

[target]
views = 2
held_out = 1
resolution = 16
spp = 8
placement = "ring"
elevation = [10, 10]

[fit]
params = ["metallic"]
iterations = {iterations}
spp = 1
checkpoint_every = {checkpoint_every}

[fit.init]
metallic = 0.5
"""


def write_study(folder: Path, body: str, iterations: int = 4, checkpoint_every: int = 2) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tiny.toml").write_text(TINY_FIT.format(iterations=iterations, checkpoint_every=checkpoint_every))
    path = folder / "study.toml"
    path.write_text('[study]\nbase = "tiny.toml"\n' + body)
    return path


FOUR_RUNS = """seeds = [0]
[grid]
"fit.spp" = [1, 2]
[methods.pbrfit]
[methods.tutorial]
baseline = true
baseline_resolution = 16
"""


# ---------------------------------------------------------------- the study file (no cluster)
def test_runs_are_the_product_and_ids_name_the_config(tmp_path):
    path = write_study(tmp_path, 'seeds = [0, 1]\n[grid]\n"fit.spp" = [1, 2, 4]\n"target.views" = [2, 3]\n'
                                 "[methods.a]\n[methods.b]\n\"fit.lr\" = 0.1\n")
    study = studies.load_study(path)
    assert len(study.runs) == 3 * 2 * 2 * 2
    assert len({r.id for r in study.runs}) == len(study.runs), "two different fits share an id"
    again = studies.load_study(path)
    assert [r.id for r in again.runs] == [r.id for r in study.runs], "the same fit must keep its id"
    run = next(r for r in study.runs if r.method == "b" and r.seed == 1 and r.axes == {"fit.spp": 4,
                                                                                     "target.views": 3})
    assert run.data["fit"]["lr"] == 0.1 and run.data["fit"]["seed"] == 1 and run.data["fit"]["spp"] == 4
    assert run.data["target"]["views"] == 3 and run.data["fit"]["progress"] is False


def test_axes_design_varies_one_axis_at_a_time_and_named_axes_carry_labels(tmp_path):
    path = write_study(tmp_path, 'design = "axes"\n[grid]\n"fit.spp" = [1, 2]\n'
                                 'init = [{ label = "far", "fit.init.metallic" = 0.99 },'
                                 ' { label = "mid", "fit.init.metallic" = 0.5 }]\n')
    study = studies.load_study(path)
    assert len(study.runs) == 1 + 2 + 2
    far = next(r for r in study.runs if r.axes["init"] == "far")
    assert far.varied == "init" and far.axes["fit.spp"] is None
    assert far.data["fit"]["init"]["metallic"] == 0.99 and far.data["fit"]["spp"] == 1  # the base's spp


@pytest.mark.parametrize("body, message", [
    ("[grid]\n\"fit.spp\" = 3\n", "non-empty list"),
    ("[grid]\nlight = [1, 2]\n", "named axis"),
    ("seeds = [\"a\"]\n", "study.seeds"),
    ("[methods.x]\nspeed = 2\n", "not a dotted key"),
    ("[grid]\n\"fit.lr\" = [-1]\n", "no run has a valid config"),
])
def test_study_file_mistakes_are_one_line(tmp_path, capsys, body, message):
    from fitting.cli import main

    path = write_study(tmp_path, body)
    assert main(["study", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pbrfit: error: ") and message in err and "\n" not in err, err


def test_failure_rules_and_the_pareto_front():
    table = pd.DataFrame({
        "method": ["a", "b", "a", "b", "a", "b"], "seed": [0] * 6, "x": [1, 1, 2, 2, 3, 3],
        "status": ["completed", "completed", "completed", "diverged", "completed", "pending"],
        "error": [0.1, 0.25, 0.6, 0.1, np.nan, 0.1], "error_initial": [0.5] * 6})
    got = [None if pd.isna(f) else f for f in failures(table, ["x"])["failure"]]
    assert got == ["", "over 2x the best", "above its start", "diverged", "non-finite", None]
    assert pareto_front([1, 2, 3, 4], [0.5, 0.6, 0.2, 0.2]) == [0, 2]
    # Under design = "axes" a run leaves the other axes empty: those settings still group.
    table["y"] = [None, None, 0.5, 0.5, None, None]
    got = [None if pd.isna(f) else f for f in failures(table, ["x", "y"])["failure"]]
    assert got == ["", "over 2x the best", "above its start", "diverged", "non-finite", None]


def test_the_error_compares_methods_on_the_same_measure(tmp_path):
    # pbrfit reports an identifiable RMSE, the tutorial loop does not: the error the charts and the
    # "twice the best" rule read is the seen RMSE for both; the identifiable one is a column apart.
    study = studies.load_study(write_study(tmp_path, "[methods.pbrfit]\n[methods.tutorial]\nbaseline = true\n"))
    ours, theirs = study.runs
    rows = {ours.id: {"status": "completed", "a.rmse_seen": 0.30, "a.rmse_identifiable": 0.05, "b.rmse_seen": 0.10,
                      "error": 0.075, "error_initial": 0.5},  # "error" as an earlier worker wrote it
            theirs.id: {"status": "completed", "a.rmse_seen": 0.20, "b.rmse_seen": 0.10, "error_initial": 0.5}}
    table = studies.table_of(study, rows).set_index("method")
    assert table.loc["pbrfit", "error"] == pytest.approx(0.20) and table.loc["tutorial", "error"] == pytest.approx(0.15)
    assert table.loc["pbrfit", "error_identifiable"] == pytest.approx(0.075)
    assert table.loc["tutorial", "error_identifiable"] == pytest.approx(0.15)
    assert list(failures(table.reset_index(), [])["failure"]) == ["", ""], "0.20 is not over twice 0.15"
    from fitting.study_worker import _summary  # the worker's row: the same two errors

    summary = _summary({"params": {"a": {"rmse_seen": 0.3, "rmse_identifiable": 0.05, "rmse_initial": 0.5},
                                   "b": {"rmse_seen": 0.1, "rmse_initial": 0.5}}})
    assert summary["error"] == pytest.approx(0.2) and summary["error_identifiable"] == pytest.approx(0.075)


def test_a_worker_that_cannot_see_the_files_is_told_so(tmp_path):
    problems = studies.check_access([str(tmp_path / "missing.toml")], str(tmp_path / "out"))
    assert problems == [f"cannot read {tmp_path / 'missing.toml'}"]
    assert studies.check_access([], str(tmp_path / "out")) == []


# ---------------------------------------------------------------- real clusters
def test_local_cluster_runs_a_four_run_study(tmp_path):
    path = write_study(tmp_path, FOUR_RUNS)
    outcome = studies.run_study(path, tmp_path / "out", workers=2, progress=False)
    table = pd.read_parquet(tmp_path / "out" / "results.parquet")
    assert len(table) == 4 and not outcome.interrupted
    expected = ["id", "method", "seed", "fit.spp", "status", "message", "seconds", "iterations",
                "held_out_psnr", "worker"]
    assert list(table.columns[:8]) == expected[:8] and {"held_out_psnr", "worker"} <= set(table.columns)
    for param in ("sphere_r0_m0.bsdf.metallic", "sphere_r0_m1.bsdf.metallic"):
        assert {f"{param}.rmse_seen", f"{param}.seen_fraction"} <= set(table.columns)
    assert list(table["status"]) == ["completed"] * 4, table[["status", "message"]]
    assert sorted(table["method"]) == ["pbrfit", "pbrfit", "tutorial", "tutorial"]
    assert table["held_out_psnr"].between(5, 80).all() and (table["iterations"] > 0).all()
    pids = {int(w.rsplit(":", 1)[1]) for w in table["worker"]}
    assert os.getpid() not in pids, "the runs must run in the cluster's worker processes"
    assert (table["threads"] == max(1, (os.cpu_count() or 1) // 2)).all()
    for rid in table["id"]:
        report = json.loads((tmp_path / "out" / "runs" / rid / "report.json").read_text())
        assert {"seconds", "iterations", "params", "held_out_psnr"} <= set(report)
    assert len(pd.read_csv(tmp_path / "out" / "results.csv")) == 4
    for name in ("index.html", "pareto.png", "stability.png"):
        assert (tmp_path / "out" / name).stat().st_size > 1000


def test_a_broken_cell_is_recorded_as_failed_and_the_others_finish(tmp_path):
    # count = 1 passes the config's checks but the preset refuses it inside the worker; lr = -1 is caught
    # before anything is sent.
    path = write_study(tmp_path, '[grid]\n"scene.options.count" = [2, 1]\n"fit.lr" = [0.05, -1.0]\n')
    studies.run_study(path, tmp_path / "out", workers=2, progress=False)
    table = pd.read_parquet(tmp_path / "out" / "results.parquet").set_index(["scene.options.count", "fit.lr"])
    assert table.loc[(2, 0.05), "status"] == "completed"
    assert table.loc[(1, 0.05), "status"] == "error" and "count: must be a whole number in [2, 32]" in table.loc[(1, 0.05), "message"]
    for count in (1, 2):
        assert table.loc[(count, -1.0), "status"] == "error"
        assert "fit.lr must be a positive number" in table.loc[(count, -1.0), "message"]


def test_resume_after_an_interruption_runs_each_fit_exactly_once(tmp_path):
    path = write_study(tmp_path, 'seeds = [0, 1]\n[grid]\n"fit.spp" = [1, 2]\n', iterations=60, checkpoint_every=5)
    out = tmp_path / "out"

    def ctrl_c(row):
        raise KeyboardInterrupt  # as if Ctrl-C came after the first finished run

    first = studies.run_study(path, out, workers=2, progress=False, on_result=ctrl_c)
    assert first.interrupted
    before = pd.read_parquet(out / "results.parquet").set_index("id")
    finished = set(before.index[before["status"] == "completed"])
    assert 1 <= len(finished) < 4, before["status"]
    checkpointed = {rid for rid in before.index if (out / "runs" / rid / "checkpoint" / "state.json").exists()
                    and rid not in finished}

    with pytest.raises(studies.StudyError, match="--resume"):
        studies.run_study(path, out, workers=2, progress=False)
    studies.run_study(path, out, workers=2, progress=False, resume=True)
    after = pd.read_parquet(out / "results.parquet").set_index("id")
    assert len(after) == 4 and after.index.is_unique and (after["status"] == "completed").all()
    for rid in finished:  # never repeated
        assert after.loc[rid, "attempts"] == 1 and after.loc[rid, "started"] == before.loc[rid, "started"]
    for rid in checkpointed:  # continued from the checkpoint, not started over
        assert bool(after.loc[rid, "resumed"]), rid
    assert (after["iterations"] == 60).all(), after["iterations"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args, **kwargs):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_" + args[0], *args[1:]], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **kwargs)


def test_an_external_scheduler_runs_the_study_on_its_workers(tmp_path):
    path = write_study(tmp_path, FOUR_RUNS)
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = []
    try:
        procs.append(_dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"))
        # --no-nanny: the worker process is the one started here, so its pid is the one to find in the table.
        for _ in range(2):
            procs.append(_dask("worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                               "--host", "127.0.0.1"))
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        studies.run_study(path, tmp_path / "out", scheduler=address, progress=False)
        table = pd.read_parquet(tmp_path / "out" / "results.parquet")
        assert len(table) == 4 and (table["status"] == "completed").all(), table[["status", "message"]]
        worker_pids = {p.pid for p in procs[1:]}
        pids = {int(w.rsplit(":", 1)[1]) for w in table["worker"]}
        assert pids <= worker_pids and pids, (pids, worker_pids)
    finally:
        for proc in reversed(procs):
            proc.terminate()
        deadline = time.monotonic() + 15
        for proc in procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


def test_a_cell_that_is_the_base_point_is_the_same_run(tmp_path):
    path = write_study(tmp_path, 'design = "axes"\n[grid]\n"fit.spp" = [1, 2]\n')  # the base has spp = 1
    study = studies.load_study(path)
    assert len(study.runs) == 3 and study.runs[0].id == study.runs[1].id != study.runs[2].id
    table = studies.table_of(study, {study.runs[0].id: {"status": "completed", "axis": None, "fit.spp": None}})
    assert list(table["fit.spp"].isna()) == [True, False, False]
    assert list(table["axis"].isna()) == [True, False, False] and table["axis"][1] == "fit.spp"
    assert list(table["status"]) == ["completed", "completed", "pending"]


@pytest.mark.parametrize("extra, message", [(["--workers", "0"], "at least 1"),
                                            (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler")])
def test_command_line_mistakes_are_one_line(tmp_path, capsys, extra, message):
    from fitting.cli import main

    path = write_study(tmp_path, FOUR_RUNS)
    assert main(["study", str(path), "--out", str(tmp_path / "out"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pbrfit: error: ") and message in err and "\n" not in err, err


# ---------------------------------------------------------------- corpus cases in a study
#: Every run of a corpus study made tiny: two 16² views of 8 spp, a few steps.
TINY_CORPUS = ('overrides = { "target.views" = 2, "target.held_out" = 1, "target.resolution" = 16, '
               '"target.spp" = 8, "fit.spp" = 1, "fit.iterations" = 4, "fit.checkpoint_every" = 2 }\n')


def write_corpus_study(folder: Path, body: str, head: str = 'corpus = "dark"\n') -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "study.toml"
    path.write_text("[study]\n" + head + body)
    return path


def test_a_study_starts_from_corpus_cases_by_name(tmp_path):
    from fitting import corpus

    path = write_corpus_study(tmp_path, TINY_CORPUS + 'design = "axes"\n[grid]\ncase = [\n'
                              '  { label = "rough_low", corpus = "rough_low", "fit.spp" = 2 },\n'
                              '  { label = "rough_high", corpus = "rough_high", methods = ["pbrfit"] },\n]\n'
                              "[methods.pbrfit]\n[methods.tutorial]\nbaseline = true\n")
    study = studies.load_study(path)
    # The base point (dark) x 2 methods, rough_low x 2, rough_high with pbrfit only.
    assert [(r.corpus, r.method) for r in study.runs] == [
        ("dark", "pbrfit"), ("dark", "tutorial"), ("rough_low", "pbrfit"), ("rough_low", "tutorial"),
        ("rough_high", "pbrfit")]
    assert len({r.id for r in study.runs}) == 5 and not any(r.invalid for r in study.runs)
    low = study.runs[2]
    case_config, needs_scene = corpus.study_config("rough_low")
    assert needs_scene and "scene_dict" not in low.data["scene"], "a function travels in no config"
    assert low.data["fit"]["params"] == case_config["fit"]["params"] == ["roughness"]
    assert low.data["fit"]["seconds"] == corpus.SECONDS  # the corpus runner's budget, unless overridden
    assert low.data["target"]["resolution"] == 16 and low.data["fit"]["spp"] == 2  # study, then value overrides
    assert low.source == "corpus:rough_low" and low.base_dir == str(tmp_path.resolve())
    # The same case under a study file elsewhere is a different run only through its folder.
    assert studies.run_id(low.data, low.base_dir, None, "rough_low") == low.id
    assert studies.run_id(low.data, low.base_dir, None, "rough_high") != low.id


@pytest.mark.parametrize("head, body, message", [
    ('corpus = "drak"\n', "", "no corpus case 'drak' (did you mean 'dark'?)"),
    ('corpus = "dark"\nbase = "x.toml"\n', "", "both base and corpus"),
    ('corpus = "dark"\n', '[grid]\ncase = [{ label = "a", methods = ["fast"] }]\n[methods.pbrfit]\n', "no method 'fast'"),
    ('corpus = "dark"\n', '[grid]\ncase = [{ label = "a", corpus = 3 }]\n', "corpus must name a corpus case"),
    ('corpus = "dark"\noverrides = { speed = 1 }\n', "", "study.overrides: 'speed' is not a dotted key"),
])
def test_corpus_study_mistakes_are_one_line(tmp_path, capsys, head, body, message):
    from fitting.cli import main

    path = write_corpus_study(tmp_path, body, head=head)
    assert main(["study", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"pbrfit: error: {path}: ") and message in err and "\n" not in err, err


def test_a_procedural_corpus_case_runs_on_the_cluster(tmp_path):
    # The dark case's scene is a Python function: each worker rebuilds it from the case's name.
    path = write_corpus_study(tmp_path, TINY_CORPUS + "[methods.pbrfit]\n[methods.tutorial]\nbaseline = true\n"
                              "baseline_resolution = 16\n")
    studies.run_study(path, tmp_path / "out", workers=2, progress=False, charts=False)
    table = pd.read_parquet(tmp_path / "out" / "results.parquet")
    assert list(table["status"]) == ["completed", "completed"], table[["status", "message"]]
    assert (table["iterations"] == 4).all() and table["error"].between(0, 1).all()
    assert table["error_initial"].between(0.05, 1).all(), "the dark case's metallic must start away from its truth"
    for rid in table["id"]:
        assert json.loads((tmp_path / "out" / "runs" / rid / "run.json").read_text())["corpus"] == "dark"


STUDY_FILES = sorted((ROOT / "studies").glob("*.toml")) + sorted((ROOT / "studies" / "small").glob("*.toml"))


@pytest.mark.parametrize("path", [p for p in STUDY_FILES if "[study]" in p.read_text()],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_the_projects_study_files_set_no_refused_option(path):
    from fitting.corpus import CaseUnavailable, case

    for name in ("waterbottle_sky", "metalness", "bump"):
        try:
            case(name)
        except CaseUnavailable:
            pytest.skip(f"the course's assets are absent (corpus case {name})")
    study = studies.load_study(path)
    refused = [(r.axes, r.invalid) for r in study.runs if r.invalid]
    assert not refused, refused[:3]
