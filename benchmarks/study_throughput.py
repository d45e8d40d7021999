"""Study throughput: the same runs on the default local Dask cluster against one after another on all cores.

Each run is the same fit (``examples/spheres_procedural.toml`` at 128² views, a fixed step count so
that both ways do the same work; a different seed each). "Back to back": one process, Dr.Jit on
every core, ``fitting.study.run_one`` for each run in turn. "Cluster": ``pbrfit study`` with its
default ``LocalCluster`` (one single-threaded worker per core). Both ways are repeated, alternating,
to show the noise of a shared machine. Per-run overhead is split into the cluster's start (process
start and imports), the scheduling gap between one run's end and the next one's start on a worker,
and each run's own set-up (scene load, target render, kernel compilation, held-out renders, writes:
its wall time minus its fit loop's seconds); the scene load and target render are also timed alone.

Writes ``docs/results/study_throughput.json``.

    python benchmarks/study_throughput.py [--runs 6] [--iterations 60] [--repeats 2]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

from fitting import study as studies  # noqa: E402
from fitting.study_worker import set_threads  # noqa: E402

RESULTS = ROOT / "docs" / "results"


def study_file(folder: Path, runs: int, iterations: int, resolution: int) -> Path:
    path = folder / "throughput.toml"
    path.write_text(f"""[study]
base = "{ROOT / 'examples' / 'spheres_procedural.toml'}"
seeds = {list(range(runs))}

[methods.pbrfit]
"fit.iterations" = {iterations}
"fit.seconds" = 100000.0
"target.resolution" = {resolution}
""")
    return path


def back_to_back(study_path: Path, out: Path) -> dict:
    """Every run in this process, one after another, Dr.Jit on all cores."""
    study = studies.load_study(study_path)
    cores = os.cpu_count() or 1
    t0 = time.perf_counter()
    rows = []
    for run in study.runs:
        payload = {"id": run.id, "method": run.method, "seed": run.seed, "axes": run.axes, "varied": run.varied,
                   "data": run.data, "base_dir": run.base_dir, "source": run.source, "baseline": run.baseline}
        rows.append(studies.run_one(payload, str(out), "back-to-back", cores))
    total = time.perf_counter() - t0
    return {"mode": "back to back", "threads": cores, "workers": 1, "total_seconds": total, "rows": rows}


def on_cluster(study_path: Path, out: Path) -> dict:
    t0 = time.time()
    outcome = studies.run_study(study_path, out, progress=False, charts=False)
    total = time.time() - t0
    table = outcome.table
    rows = table.to_dict("records")
    first_start = min(r["started"] for r in rows)
    # The gap on each worker between the end of one run and the start of the next: scheduling.
    gaps = []
    for _, group in table.sort_values("started").groupby("worker"):
        ends = (group["started"] + group["wall_seconds"]).tolist()
        starts = group["started"].tolist()
        gaps += [s - e for s, e in zip(starts[1:], ends[:-1])]
    return {"mode": "cluster", "workers": int(table["worker"].nunique()), "threads": int(table["threads"].iloc[0]),
            "total_seconds": total, "start_to_first_run_seconds": first_start - t0,
            "scheduling_gap_seconds": gaps, "rows": rows}


def setup_alone(study_path: Path) -> dict:
    """The scene load, and the whole set-up of a fit (scene, cameras, target renders), timed on their own."""
    from fitting import config_from_dict
    from fitting.optimize import _Setup
    from fitting.views import load_scene

    run = studies.load_study(study_path).runs[0]
    config = config_from_dict(run.data, base_dir=run.base_dir, path=run.source)
    set_threads(os.cpu_count() or 1)
    t0 = time.perf_counter()
    load_scene(config)
    t1 = time.perf_counter()
    _Setup(config, None, reuse_targets=False)
    t2 = time.perf_counter()
    return {"scene_load_seconds": t1 - t0, "setup_seconds": t2 - t1,
            "note": "setup: scene load + cameras + target renders + texel observations, all cores"}


def summarise(result: dict) -> dict:
    rows = result["rows"]
    n = len(rows)
    loop = [r["seconds"] for r in rows]
    overhead = [r["wall_seconds"] - r["seconds"] for r in rows]
    out = {k: v for k, v in result.items() if k != "rows"}
    out.update(runs=n, runs_per_hour=3600 * n / result["total_seconds"],
               mean_loop_seconds=sum(loop) / n, mean_run_wall_seconds=sum(r["wall_seconds"] for r in rows) / n,
               mean_in_run_setup_seconds=sum(overhead) / n,
               statuses=sorted({r["status"] for r in rows}),
               mean_error=sum(r["error"] for r in rows) / n)
    if "scheduling_gap_seconds" in out:
        gaps = out.pop("scheduling_gap_seconds")
        out["mean_scheduling_gap_seconds"] = sum(gaps) / len(gaps) if gaps else None
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=6)
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        path = study_file(Path(tmp), args.runs, args.iterations, args.resolution)
        setup = setup_alone(path)
        print("set-up alone:", json.dumps(setup))
        for k in range(args.repeats):
            for mode in ("back to back", "cluster"):
                out = Path(tmp) / f"{mode.replace(' ', '_')}_{k}"
                result = back_to_back(path, out) if mode == "back to back" else on_cluster(path, out)
                summary = summarise(result)
                summary["repeat"] = k
                results.append(summary)
                print(json.dumps(summary))
    record = {"machine": f"{os.cpu_count()}-core {platform.machine()} CPU, shared with other jobs",
              "case": f"examples/spheres_procedural.toml at {args.resolution}², {args.iterations} steps a run, "
                      f"{args.runs} runs (seeds 0-{args.runs - 1})",
              "setup_alone": setup, "results": results}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "study_throughput.json").write_text(json.dumps(record, indent=1, default=float))
    for r in results:
        print(f"{r['mode']:13s} repeat {r['repeat']}: {r['runs_per_hour']:.0f} runs/h "
              f"({r['total_seconds']:.0f} s for {r['runs']} runs; loop {r['mean_loop_seconds']:.1f} s, "
              f"in-run set-up {r['mean_in_run_setup_seconds']:.1f} s a run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
