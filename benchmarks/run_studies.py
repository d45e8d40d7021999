"""Run the small studies behind docs/studies.md and docs/stability.md, and keep their results in docs/results.

For each study (default: ``studies/small/speed_accuracy.toml`` and ``studies/small/stability.toml``) this
runs ``pbrfit study`` on the default local cluster into ``--out/<name>`` (resumable: run it again with the
same ``--out`` to continue), then copies the table (``docs/results/study_<name>.json``, the run folders
left out), the Pareto chart and the stability chart (``docs/results/study_<name>_*.png``).

    python benchmarks/run_studies.py --out /tmp/studies [--studies small/speed_accuracy,small/stability]
    python benchmarks/run_studies.py --tables small/stability     # the kept table as Markdown, no run

``--tables`` prints one Markdown row per run of the kept ``docs/results/study_<name>.json`` (grid
values, method, status or failure, steps, the map error at the start and the end, each fitted
parameter's RMSE over its seen texels and, in parentheses, over its identifiable ones where the fit
reports them): the tables docs/stability.md quotes. A second call with the same ``--out`` after
every run finished only rewrites the table, charts and record (with the first call's wall time).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

from fitting import study as studies  # noqa: E402
from fitting.study_charts import failures, stability_rows  # noqa: E402

RESULTS = ROOT / "docs" / "results"
#: Columns that only make sense on the machine that ran them.
LOCAL_COLUMNS = ("started",)


def _clean(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def export(study_path: Path, out: Path, name: str, wall: float) -> dict:
    study = studies.load_study(study_path)
    import pandas as pd

    table = pd.read_parquet(out / "results.parquet")
    frame = failures(table, study.axes)
    rows = [{k: _clean(v) for k, v in r.items() if k not in LOCAL_COLUMNS} for r in frame.to_dict("records")]
    record = {"study": str(study_path.relative_to(ROOT)), "machine": f"{os.cpu_count()}-core {platform.machine()} "
              "CPU, shared with other jobs", "wall_seconds": wall, "runs": len(rows),
              "load_average_at_export": [round(x, 2) for x in os.getloadavg()],
              "stability": [{k: _clean(v) for k, v in r.items()} for r in stability_rows(frame, study.axes)],
              "table": rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"study_{name}.json").write_text(json.dumps(record, indent=0, default=str))
    for chart in ("pareto", "stability"):
        shutil.copyfile(out / f"{chart}.png", RESULTS / f"study_{name}_{chart}.png")
    return record


def _short(param: str) -> str:
    """A parameter's column name without the scene path (``ball.bsdf.roughness.data`` -> ``roughness``)."""
    parts = [p for p in param.split(".") if p not in ("bsdf", "data", "value", "nested_bsdf")]
    return parts[-1] if len(parts) == 1 or not parts[0].startswith("sphere_") else f"{parts[0]}.{parts[-1]}"


def _number(value, digits: int = 3) -> str:
    return "" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def _param_cell(row: dict, param: str) -> str:
    """A parameter's RMSE over its seen texels, and over its identifiable ones in parentheses where reported."""
    seen, identifiable = _number(row.get(f"{param}.rmse_seen")), _number(row.get(f"{param}.rmse_identifiable"))
    return f"{seen} ({identifiable})" if seen and identifiable else seen


def markdown_table(record: dict) -> str:
    """One row per run of a kept study record: its grid values, method, outcome and errors."""
    rows = record["table"]
    meta = {"id", "method", "seed", "status", "message", "seconds", "iterations", "held_out_psnr", "worker", "axis",
            "attempts", "resumed", "threads", "error", "error_identifiable", "error_initial", "wall_seconds", "failure",
            "started"}
    params = sorted({k[:-len(".rmse_seen")] for r in rows for k in r if k.endswith(".rmse_seen")})
    axes = [k for k in rows[0] if k not in meta and not k.endswith((".rmse_seen", ".rmse_identifiable",
                                                                   ".seen_fraction"))] if rows else []
    head = ["setting", "method", "outcome", "steps", "start", "error"] + [_short(p) for p in params]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        setting = "; ".join(f"{a} = {r[a]}" for a in axes if _clean(r.get(a)) is not None) or "base point"
        outcome = r["status"] if r["status"] != "completed" else (r.get("failure") or "ok")
        cells = [setting, r["method"], outcome, str(r.get("iterations") or ""), _number(r.get("error_initial")),
                 _number(r.get("error"))] + [_param_cell(r, p) for p in params]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path)
    parser.add_argument("--studies", default="small/speed_accuracy,small/stability")
    parser.add_argument("--tables", help="print the kept tables of these studies (comma-separated) and exit")
    args = parser.parse_args()
    if args.tables:
        for entry in args.tables.split(","):
            record = json.loads((RESULTS / f"study_{entry.replace('/', '_')}.json").read_text())
            print(f"## {record['study']}: {record['runs']} runs, {record['wall_seconds']:.0f} s, {record['machine']}\n")
            print(markdown_table(record) + "\n")
        return 0
    if args.out is None:
        parser.error("--out is required to run studies")
    for entry in args.studies.split(","):
        path = ROOT / "studies" / f"{entry}.toml"
        name = entry.replace("/", "_")
        out = args.out / name
        t0 = time.time()
        outcome = studies.run_study(path, out, resume=(out / "runs").exists(), progress=False)
        wall = time.time() - t0
        kept = RESULTS / f"study_{name}.json"
        if outcome.counts["skipped"] == outcome.counts["total"] and kept.exists():
            wall = json.loads(kept.read_text()).get("wall_seconds", wall)  # nothing ran: the runs' own time
        record = export(path, out, name, wall)
        statuses = {}
        for row in record["table"]:
            statuses[row["status"]] = statuses.get(row["status"], 0) + 1
        print(f"{entry}: {record['runs']} runs in {wall:.0f} s, {statuses}, interrupted={outcome.interrupted}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
