"""Run the small studies behind docs/studies.md and docs/stability.md, and keep their results in docs/results.

For each study (default: ``studies/small/speed_accuracy.toml`` and ``studies/small/stability.toml``) this
runs ``pbrfit study`` on the default local cluster into ``--out/<name>`` (resumable: run it again with the
same ``--out`` to continue), then copies the table (``docs/results/study_<name>.json``, the run folders
left out), the Pareto chart and the stability chart (``docs/results/study_<name>_*.png``).

    python benchmarks/run_studies.py --out /tmp/studies [--studies small/speed_accuracy,small/stability]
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
              "stability": [{k: _clean(v) for k, v in r.items()} for r in stability_rows(frame, study.axes)],
              "table": rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"study_{name}.json").write_text(json.dumps(record, indent=0, default=str))
    for chart in ("pareto", "stability"):
        shutil.copyfile(out / f"{chart}.png", RESULTS / f"study_{name}_{chart}.png")
    return record


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--studies", default="small/speed_accuracy,small/stability")
    args = parser.parse_args()
    for entry in args.studies.split(","):
        path = ROOT / "studies" / f"{entry}.toml"
        name = entry.replace("/", "_")
        out = args.out / name
        t0 = time.time()
        outcome = studies.run_study(path, out, resume=(out / "runs").exists(), progress=False)
        wall = time.time() - t0
        record = export(path, out, name, wall)
        statuses = {}
        for row in record["table"]:
            statuses[row["status"]] = statuses.get(row["status"], 0) + 1
        print(f"{entry}: {record['runs']} runs in {wall:.0f} s, {statuses}, interrupted={outcome.interrupted}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
