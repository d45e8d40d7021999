"""The analysis of finished corpus fits, run again on the very same estimates: what a change to the uncertainty
or the model selection does, with the fits themselves held fixed.

For each case folder that ``benchmarks/corpus.py --out DIR`` left, the folder is copied and the fit resumed
from its final checkpoint (a finished fit resumes straight into its analysis: ``fitting.fit(..., resume=True)``),
so the uncertainty, every candidate's renders, the refit and the flips run again, at their fixed seeds, on the
estimates of the original run. It prints, per parameter, the original report's figures beside the new ones and
writes both to a JSON record.

    python benchmarks/corpus_reanalyse.py --fits /tmp/c120/out --cases waterbottle_sky --seconds 120 \\
        --results /tmp/reanalysed [--set fitting.coarse.COARSER_LEVELS=0] [--fit detail_release=0.25]

``--set`` changes a module constant of the analysis for the run (one the code reads when it runs, not a default
bound into a signature): the same estimates analysed with and without a part of it.
"""
from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)
from records import override  # noqa: E402

FIGURES = ("model", "regions", "map_level", "rmse_seen", "rmse_identifiable", "identifiable_fraction",
           "calibration", "unidentifiable_by")


def shown(value) -> str:
    """A figure as the printed table gives it: a number to four significant digits (a string cut to its first
    characters had printed an error of 1.49e-08 as 1.4901), a level as its sides."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list) and all(isinstance(side, int) for side in value):
        return "x".join(map(str, value))
    return str(value)


def figures(report: dict) -> dict:
    return {name: {k: entry.get(k) for k in FIGURES} for name, entry in report["params"].items()}


def reanalyse(name: str, fits: Path, work: Path, seconds: float, steps: int | None,
              method: dict | None = None) -> dict:
    from corpus import case_table
    from fitting import config_from_dict, fit
    from fitting.corpus import case

    source = fits / name
    before = json.loads((source / "report.json").read_text())
    target = work / name
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(source, target)
    t0 = time.perf_counter()
    result = fit(config_from_dict(case_table(case(name), seconds, steps, method)), target, resume=True)
    return {"before": figures(before), "after": figures(result.report), "iterations": result.report["iterations"],
            "analysis_seconds": result.report.get("analysis_seconds"), "wall_seconds": time.perf_counter() - t0,
            "analysis_error": result.report.get("analysis_error")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fits", type=Path, required=True, help="the --out folder of a corpus run")
    parser.add_argument("--cases", required=True, help="comma-separated case names")
    parser.add_argument("--seconds", type=float, default=120, help="the budget the fits ran with")
    parser.add_argument("--steps", type=int, default=None, help="the step count they ran with, if any")
    parser.add_argument("--fit", action="append", default=[], metavar="NAME=VALUE",
                        help="the [fit] option of the method's variant the fits ran with, as given to corpus.py")
    parser.add_argument("--results", type=Path, default=Path("reanalysed"))
    parser.add_argument("--set", action="append", default=[], metavar="MODULE.NAME=VALUE",
                        help="change a module constant of the analysis for this run, e.g. "
                             "fitting.coarse.COARSER_LEVELS=0 (repeatable)")
    args = parser.parse_args(argv)
    from corpus import UsageError, method_options

    try:
        method = method_options(args.fit)
    except UsageError as error:
        raise SystemExit(f"pbrfit: error: {error}") from None
    changed = dict(override(a) for a in args.set)
    args.results.mkdir(parents=True, exist_ok=True)
    record = {"benchmark": "corpus_reanalyse", "command": " ".join(sys.argv), "machine": platform.processor() or
              platform.machine(), "changed": changed, **({"method_options": method} if method else {}), "cases": {}}
    failed = []
    for name in args.cases.split(","):
        done = record["cases"][name] = reanalyse(name, args.fits, args.results / "out", args.seconds, args.steps,
                                                   method)
        print(f"\n== {name} ({done['iterations']} steps; analysis {done['analysis_seconds']:.0f} s)")
        if done["analysis_error"]:  # the figures after are the fit's estimates, not a reanalysis: say so first
            failed.append(name)
            print(f"  the analysis failed: {done['analysis_error']}")
        for pname, after in done["after"].items():
            before = done["before"].get(pname, {})
            cells = "  ".join(f"{k}: {shown(before.get(k))} -> {shown(after.get(k))}" for k in FIGURES
                              if k != "unidentifiable_by")
            causes = after.get("unidentifiable_by") or {}
            wide = ", ".join(f"{term} {100 * share:.0f}%" for term, share in causes.items())
            print(f"  {pname}: {cells}" + (f"  not identifiable by: {wide}" if wide else ""))
    (args.results / "reanalysed.json").write_text(json.dumps(record, indent=2))
    print(f"\nwrote {args.results / 'reanalysed.json'}")
    if failed:
        print(f"pbrfit: error: the analysis failed on {', '.join(failed)} (see each case's errors.log)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
