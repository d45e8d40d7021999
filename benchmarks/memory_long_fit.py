"""RSS against steps over a long fit on a tiny scene (issue 14: memory flat over long fits).

A sphere with a 16² roughness map under the procedural sky, 4 views at 8², 1 spp,
one ladder level (so nothing changes size), no output folder (no checkpoint
writes). Every ``--every`` steps a hook records the resident set size. Writes
``docs/results/memory_long_fit.json`` (one run per ``--label``, earlier ones kept) and the chart
``docs/results/memory_long_fit.png``.

    python benchmarks/memory_long_fit.py              # 10 000 steps: 20 s here (frozen step), 12 min traced
    python benchmarks/memory_long_fit.py --steps 2000 --out /tmp/m.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "fitting"))

import materials  # noqa: F401,E402  (picks libLLVM before Mitsuba)
from fit_fixtures import make_config, sphere_scene, stripes  # noqa: E402
from fitting import fit  # noqa: E402


def rss_mb() -> float:
    """The process's resident set size now (Linux: /proc/self/statm, pages)."""
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def tiny_config(steps: int):
    """4 views at 8², 1 spp, a 16² map held at one level for the whole fit."""
    return make_config(sphere_scene(stripes()), ["roughness"], res=8, iterations=steps, spp=1,
                       views_per_step=1, start_resolution=16, max_resolution=16, checkpoint_every=10 ** 9)


def measure(steps: int, every: int) -> dict:
    samples = []
    t0 = time.perf_counter()

    def hook(run):
        if run.state.step % every == 0 or run.state.step == 1:
            samples.append({"step": run.state.step, "rss_mb": round(rss_mb(), 2),
                            "wall_s": round(time.perf_counter() - t0, 2)})

    result = fit(tiny_config(steps), hooks=(hook,))
    return {"steps": result.report["iterations"], "status": result.status, "samples": samples,
            "history_entries": len(result.report["history"])}


def chart(record: dict, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    for label, run in record["runs"].items():
        steps = [s["step"] for s in run["samples"]]
        ax.plot(steps, [s["rss_mb"] for s in run["samples"]], label=label)
    ax.set_xlabel("step")
    ax.set_ylabel("RSS (MB)")
    ax.set_title("RSS over a 10 000-step fit (4 views at 8², 1 spp, 16² map)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--label", default="current")
    parser.add_argument("--no-chart", action="store_true", help="write the JSON record only")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "memory_long_fit.json")
    args = parser.parse_args()
    run = measure(args.steps, args.every)
    record = json.loads(args.out.read_text()) if args.out.exists() else {}
    record.setdefault("runs", {})[args.label] = run
    record["machine"] = f"{os.cpu_count()}-core {platform.machine()} CPU, shared"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1))
    if not args.no_chart:
        chart(record, args.out.with_suffix(".png"))
    at = {s["step"]: s["rss_mb"] for s in run["samples"]}
    for step in sorted(at):
        if step in (1, 100, 1000, 2000, 5000, args.steps) or step % 1000 == 0:
            print(f"step {step:6d}: RSS {at[step]:7.1f} MB")


if __name__ == "__main__":
    main()
