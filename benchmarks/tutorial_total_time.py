"""The tutorial loop given pbrfit's whole time: the fit's budget and the analysis after it.

The corpus's headline sets pbrfit, fitted for the budget (120 s; the headline's step counts take that long on a
quiet machine), against the tutorial loop run for the same seconds. pbrfit's analysis (the uncertainty, the model
selection, the refit) runs after the budget and is not charged to it (``analysis_seconds`` in each report), yet its
answer is the analysed one. So here the loop runs, case by case, for the budget plus that case's analysis seconds,
read from a reanalysis record of the headline's own fits (``benchmarks/corpus_reanalyse.py``, one case after
another), and its map error is read twice from the same run: at the budget and at the end. Each is set against
pbrfit's RMSE over seen texels from the headline (``docs/results/corpus.json``); the ratio is the loop's error over
pbrfit's, as in the headline.

Prints a row per case and parameter and the tally against the 3x target at both times; writes
``--results``/``--name`` after every case (an interrupted run keeps what it measured).

    python benchmarks/tutorial_total_time.py --corpus docs/results/corpus.json \\
        --analysis docs/results/corpus_reanalysed_plain_mean.json [--cases atlas,dark] [--results docs/results]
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

import corpus  # noqa: E402
import corpus_cases  # noqa: E402
from corpus import UsageError  # noqa: E402  (the corpus's own: a bad argument or record, one line for the user)


def load_record(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except OSError as error:
        raise UsageError(f"{path}: cannot read the {what} record ({error.strerror or error})") from None
    except json.JSONDecodeError as error:
        raise UsageError(f"{path}: not JSON ({error.msg}, line {error.lineno}); expected the {what} record") from None
    if not isinstance(data.get("cases"), dict):
        raise UsageError(f"{path}: no 'cases' table; expected the {what} record")
    return data


def analysis_seconds(record: dict, name: str):
    """The analysis's seconds of one case in a ``corpus_reanalyse.py`` record (None where it has no such case)."""
    seconds = record["cases"].get(name, {}).get("analysis_seconds")
    return float(seconds) if isinstance(seconds, (int, float)) else None


def error_at(history: list, seconds: float) -> dict:
    """{param: RMSE} of the loop's last step at or before ``seconds`` of its clock (its start if none)."""
    entry = history[0]
    for item in history:
        if item["t"] > seconds:
            break
        entry = item
    return dict(entry["map_error"])


def ratio(tutorial, ours):
    return corpus.ratio_of(corpus.number(tutorial), corpus.number(ours))


def run_case(name: str, budget: float, analysis: float, ours: dict) -> dict:
    """The loop on one case for ``budget + analysis`` seconds: its errors at the budget and at the end."""
    from fitting import config_from_dict
    from fitting.baseline import baseline_fit

    case = corpus_cases.cases()[name]()
    if case is None:
        return None
    total = budget + analysis
    print(f"\n== {name}: the tutorial loop for {budget:g} + {analysis:.1f} s", flush=True)
    run = baseline_fit(config_from_dict(corpus.case_table(case, total)), total)
    at_budget, at_total = error_at(run["history"], budget), run["final"]
    params = {}
    for pname, entry in ours.items():
        mine = corpus.number(entry.get("rmse_seen"))
        params[pname] = {"pbrfit_rmse_seen": mine, "tutorial_at_budget": corpus.number(at_budget.get(pname)),
                         "tutorial_at_total": corpus.number(at_total.get(pname)),
                         "ratio_at_budget": ratio(at_budget.get(pname), mine),
                         "ratio_at_total": ratio(at_total.get(pname), mine)}
    return {"budget": budget, "analysis_seconds": analysis, "seconds": run["seconds"], "steps": run["steps"],
            "steps_at_budget": max(item["step"] for item in run["history"] if item["t"] <= budget),
            "params": params}


def tally(records: dict) -> dict:
    """{time: {"rows", "ahead", "three_times"}}: the headline's count (``corpus.tally``), over the rows with a ratio."""
    out = {}
    for when in ("budget", "total"):
        ratios = [p[f"ratio_at_{when}"] for rec in records.values() for p in rec["params"].values()
                  if p[f"ratio_at_{when}"] is not None]
        out[when] = {"rows": len(ratios), "ahead": sum(r > 1.0 for r in ratios),
                     "three_times": sum(r >= corpus.TARGETS["ratio"] for r in ratios)}
    return out


def print_rows(records: dict):
    print(f"\n{'case':34s} {'param':11s} {'pbrfit':>7s} {'loop@budget':>11s} {'ratio':>7s} "
          f"{'loop@total':>10s} {'ratio':>7s} {'seconds':>8s}")
    for name, rec in records.items():
        for pname, p in rec["params"].items():
            print(f"{name:34s} {pname:11s} {corpus._fmt(p['pbrfit_rmse_seen']):>7s} "
                  f"{corpus._fmt(p['tutorial_at_budget']):>11s} {corpus.ratio_text(p['ratio_at_budget']):>7s} "
                  f"{corpus._fmt(p['tutorial_at_total']):>10s} {corpus.ratio_text(p['ratio_at_total']):>7s} "
                  f"{rec['budget'] + rec['analysis_seconds']:>8.0f}")
    for when, t in tally(records).items():
        print(f"at the {when}: ahead on {t['ahead']} of {t['rows']} rows, 3x or more on {t['three_times']}")


def parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--corpus", default=str(ROOT / "docs" / "results" / "corpus.json"),
                        help="the headline's record: pbrfit's errors")
    parser.add_argument("--analysis", required=True, help="a corpus_reanalyse.py record of the headline's fits: "
                        "each case's analysis seconds")
    parser.add_argument("--cases", help="comma-separated case names (default: every case of both records)")
    parser.add_argument("--budget", type=float, default=corpus_cases.SECONDS,
                        help=f"the fit's budget (default {corpus_cases.SECONDS:g} s)")
    parser.add_argument("--results", default=str(ROOT / "docs" / "results"))
    parser.add_argument("--name", default="tutorial_total_time.json")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    try:
        headline = load_record(Path(args.corpus), "corpus")
        reanalysis = load_record(Path(args.analysis), "reanalysis")
        names = [n for n in headline["cases"] if analysis_seconds(reanalysis, n) is not None
                 and "params" in headline["cases"][n]]
        if args.cases:
            wanted = [n.strip() for n in args.cases.split(",") if n.strip()]
            missing = [n for n in wanted if n not in names]
            if missing:
                raise UsageError(f"--cases: {', '.join(missing)}: not in both {args.corpus} and {args.analysis}")
            names = wanted
        if not names:
            raise UsageError(f"no case is in both {args.corpus} and {args.analysis} (with its analysis seconds)")
    except UsageError as error:
        print(f"pbrfit: error: {error}", file=sys.stderr)
        return 2
    import mitsuba as mi

    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    records = {}
    data = {"benchmark": "tutorial_total_time", "machine": f"{os.cpu_count()}-core CPU "
            f"({platform.processor() or platform.machine()}), {mi.variant()}", "budget": args.budget,
            "command": "python benchmarks/tutorial_total_time.py --corpus CORPUS --analysis ANALYSIS"
                       + (f" --cases {args.cases}" if args.cases else ""),
            "corpus": Path(args.corpus).name, "analysis": Path(args.analysis).name, "cases": records}
    started = time.perf_counter()
    for name in names:
        record = run_case(name, args.budget, analysis_seconds(reanalysis, name), headline["cases"][name]["params"])
        if record is None:
            print(f"== {name}: skipped (shared asset missing)", flush=True)
            continue
        records[name] = record
        data["tally"] = tally(records)
        (results / args.name).write_text(json.dumps(data, indent=2))
    print_rows(records)
    print(f"\n{time.perf_counter() - started:.0f} s; wrote {results / args.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
