"""The walk at the finest ladder level, with and without the decay of a map's detail (``fit.detail_decay``).

Each case of the corpus is fitted with the method's defaults for a fixed number of steps (a step count, not
seconds: the walk is a matter of steps, and a count makes the runs the same on any machine), once per decay
value, the analysis after the last step skipped (what is measured is the optimiser's map, before any model is
chosen from it). It prints each run's map error along the fit (RMSE over the seen texels against the truth, on
the metric grid, every ``fitting.optimize.METRICS_EVERY`` steps) and its end, and writes the errors to a JSON
record and a chart (error against step, one panel per case and parameter).

    python benchmarks/detail_decay.py --cases smooth:2500,rough_high:3035 --decays 0,1 \\
        [--results docs/results/detail_decay.json]

A record that exists is updated: runs of other (case, decay) pairs are kept, so the cases can be run apart.
The step counts in the docs are those the 120-s corpus runs made (``docs/results/corpus.json``).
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
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

RESULTS = ROOT / "docs" / "results" / "detail_decay.json"


def parse_cases(text: str) -> list[tuple[str, int]]:
    """``smooth:2500,rough_high:3035`` -> [("smooth", 2500), ("rough_high", 3035)]."""
    out = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, steps = item.partition(":")
        if not steps.isdigit() or int(steps) < 1:
            raise SystemExit(f"pbrfit: error: --cases {item!r}: give CASE:STEPS, STEPS a positive whole number")
        out.append((name, int(steps)))
    if not out:
        raise SystemExit("pbrfit: error: --cases: name at least one CASE:STEPS")
    return out


def run(name: str, steps: int, decay: float) -> dict:
    """One fit of case ``name`` for ``steps`` steps with ``fit.detail_decay = decay``; its errors along the fit."""
    import corpus
    import corpus_cases
    from fitting import config_from_dict, fit, optimize

    known = corpus_cases.cases()
    if name not in known:
        raise SystemExit(f"pbrfit: error: --cases: no case {name!r}; the cases are: {', '.join(known)}")
    case = known[name]
    case = case() if callable(case) else case
    table = corpus.case_table(case, 0, steps)
    table["fit"]["detail_decay"] = float(decay)
    analyse = optimize.FitRun.analyse
    optimize.FitRun.analyse = lambda self: None  # the optimiser's map is what is measured
    try:
        t0 = time.perf_counter()
        report = fit(config_from_dict(table), None).report
        wall = time.perf_counter() - t0
    finally:
        optimize.FitRun.analyse = analyse
    history = [[h["step"], {p: round(v, 4) for p, v in h["map_error"].items()}]
               for h in report["history"] if "map_error" in h]
    final = {param: entry.get("rmse_seen") for param, entry in report["params"].items()}
    best = {param: min((e[param], s) for s, e in history if param in e) for param in final}
    return {"case": name, "decay": float(decay), "steps": report["iterations"], "seconds": report["seconds"],
            "wall_seconds": wall, "final": final, "start": {p: e.get("rmse_initial") for p, e in report["params"].items()},
            "lowest": {p: {"rmse": b[0], "step": b[1]} for p, b in best.items()}, "history": history}


def chart(records: list, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(r["case"], p) for r in records for p in r["final"]})
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, (case, param) in zip(axes.ravel(), panels):
        for r in sorted((r for r in records if r["case"] == case), key=lambda r: r["decay"]):
            pts = [(s, e[param]) for s, e in r["history"] if param in e]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=f"detail_decay {r['decay']:g}")
        ax.set_title(f"{case}: {param}", fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylabel("RMSE over seen texels")
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", required=True, help="CASE:STEPS, comma-separated")
    parser.add_argument("--decays", default="0,1", help="fit.detail_decay values, comma-separated (default 0,1)")
    parser.add_argument("--results", default=str(RESULTS), help="the JSON record (a .png chart beside it)")
    args = parser.parse_args(argv)
    os.environ.setdefault("TQDM_DISABLE", "1")
    cases = parse_cases(args.cases)
    try:
        decays = [float(x) for x in args.decays.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"pbrfit: error: --decays {args.decays!r}: give numbers, comma-separated") from None
    path = Path(args.results)
    data = json.loads(path.read_text()) if path.exists() else {"runs": []}
    import drjit as dr
    import mitsuba as mi

    data.setdefault("note", "the map after the last step, before the analysis (RMSE over seen texels on the metric grid)")
    data.update(machine=f"{platform.machine()}, {os.cpu_count()}-core CPU, {mi.variant()}",
                mitsuba=mi.__version__, drjit=dr.__version__,
                command="python benchmarks/detail_decay.py --cases CASE:STEPS,... --decays D,...")
    for name, steps in cases:
        for decay in decays:
            record = dict(run(name, steps, decay), variant="decoupled decay, next coarser level")
            ends = ", ".join(f"{p} {v:.3f} (lowest {record['lowest'][p]['rmse']:.3f} at step "
                             f"{record['lowest'][p]['step']})" for p, v in record["final"].items())
            print(f"{name}, {steps} steps, detail_decay {decay:g}: {ends}; {record['seconds']:.0f} s of steps",
                  flush=True)
            data["runs"] = [r for r in data["runs"] if (r["case"], r["decay"], r.get("variant")) !=
                            (name, decay, record["variant"])] + [record]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(data, separators=(",", ":")))
            chart([r for r in data["runs"] if r.get("variant") == record["variant"]], path.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
