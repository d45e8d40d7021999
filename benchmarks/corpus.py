"""The corpus benchmark (issue 9): every case of ``fitting/corpus.py`` (re-exported by
``benchmarks/corpus_cases.py``) with the method's defaults, against the tutorial loop at equal time.

A case sets only its scene, its views, the fitted parameters and the budget; this runner adds nothing
but the budget (``fit.seconds``, an iteration cap that the budget always reaches first, and no progress
bar). Each case is fitted with ``fitting.fit`` into its own folder under ``--out`` (maps, report.json,
renders), then the tutorial loop (``fitting.baseline.baseline_fit``) runs for the same seconds on the
same problem: scene, cameras, targets and metric.

Per case and fitted parameter it reports: the map RMSE at the start, pbrfit's RMSE over the seen texels
and over the identifiable ones, the identifiable fraction, the calibration, the chosen model, the
seconds, the tutorial loop's RMSE at equal time and the ratio (tutorial / pbrfit). The identifiable
fields, the calibration and the model come from ``report.json`` where the fitter writes them
(``identifiable_fraction``, ``rmse_identifiable``, ``calibration``, ``model``); where it does not, the
table says ``n/a``. It prints the table, and writes ``docs/results/corpus.json`` (after every case, so
an interrupted run keeps what it measured) and ``docs/results/corpus.png`` (per case: start, pbrfit
and tutorial errors).

    python benchmarks/corpus.py [--cases atlas,dark,...] [--seconds 20] [--out benchmarks/out/corpus]
                                [--results docs/results] [--list]
    python benchmarks/corpus.py --merge A/corpus.json R/reanalysed.json B/corpus.json [--results docs/results]
                                [--tutorial-from D/corpus.json] [--unaffected islands]

``--merge`` joins runs made in parts (the whole protocol at 120 s is about two and a half hours on a 2-core
machine) into one record and chart: the cases in the corpus's order, each with the command that measured it; a
reanalysis record (``benchmarks/corpus_reanalyse.py``) in the list applies to the runs before it. Runs of a
variant made without the tutorial loop (``--no-tutorial``) take its figures from ``--tutorial-from``, a run of
the same cases at the same budget that has them (the loop does not depend on the method's options); the record
and the chart say where they came from. ``--unaffected islands`` lets the runs differ in ``fit.islands`` where it
cannot change a case: every case whose fitted maps lie on several UV islands must come from runs of one variant,
whose settings the record takes; the others, each checked from its scene to have one island per map, are listed in
the record's ``unaffected``.

A case whose asset is absent is skipped with a note; a case that fails is recorded with its one-line
error and the run goes on.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

import corpus_cases  # noqa: E402
from records import override  # noqa: E402

RESULTS = ROOT / "docs" / "results"
OUT = ROOT / "benchmarks" / "out" / "corpus"

#: The issue's targets (2-core CPU, 120 s per case).
TARGETS = {"rmse_identifiable": 0.05, "identifiable_fraction": 0.70, "calibration": 0.90, "ratio": 3.0}
#: An iteration cap far above what any budget here reaches: the seconds end every fit.
ITERATIONS = 1_000_000


class UsageError(Exception):
    """A mistake on the command line: one line, exit status 2."""


# ---------------------------------------------------------------- one case
def case_table(case: dict, seconds: float, steps: int | None = None, method: dict | None = None) -> dict:
    """The case's config with the budget added, and nothing else (``steps``: a step count instead of seconds;
    ``method``: ``[fit]`` options of a variant of the method, the same for every case, from ``--fit``)."""
    table = {name: dict(value) for name, value in case["config"].items()}
    table["fit"].update(method or {})
    if steps:
        table["fit"].update(seconds=1e6, iterations=int(steps), progress=False)
    else:
        table["fit"].update(seconds=float(seconds), iterations=ITERATIONS, progress=False)
    return table


def number(value):
    """A finite float, or None (absent, not a number, NaN)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def calibration_of(entry: dict):
    """The share of seen texels within 2 sigma of the truth, as the fitter reports it (a number, or a table
    holding one), or None."""
    value = entry.get("calibration")
    if isinstance(value, dict):
        for key in ("within_2sigma", "fraction_within_2sigma", "coverage_2sigma", "fraction", "value"):
            if number(value.get(key)) is not None:
                return number(value[key])
        return None
    return number(value)


def model_of(entry: dict):
    """The model the fitter chose for this parameter (a name, or a table naming it), or None."""
    value = entry.get("model")
    if isinstance(value, dict):
        for key in ("chosen", "name", "model", "kind"):
            if isinstance(value.get(key), str):
                return value[key]
        return None
    return value if isinstance(value, str) else None


def ratio_of(baseline_rmse, ours):
    """The tutorial loop's error over pbrfit's (how many times lower pbrfit's is), or None where either is missing."""
    return baseline_rmse / ours if baseline_rmse is not None and ours else None


def param_record(entry: dict, baseline_rmse) -> dict:
    """One fitted parameter's figures: pbrfit's from its report entry, the tutorial loop's final error."""
    start, ours = number(entry.get("rmse_initial")), number(entry.get("rmse_seen"))
    base = number(baseline_rmse)
    return {"rmse_initial": start, "rmse_seen": ours,
            "rmse_identifiable": number(entry.get("rmse_identifiable")),
            "identifiable_fraction": number(entry.get("identifiable_fraction")),
            "calibration": calibration_of(entry), "model": model_of(entry), "kind": entry.get("kind"),
            "seen_fraction": number(entry.get("seen_fraction")),
            "rmse_resolved": number(entry.get("rmse_resolved")),
            "resolved_fraction": number(entry.get("resolved_fraction")),
            "offset_invariant": bool(entry.get("offset_invariant")), "ladder": entry.get("ladder"),
            "map_level": entry.get("map_level"),
            "unidentifiable_by": entry.get("unidentifiable_by"),
            "baseline_rmse": base,
            "ratio": ratio_of(base, ours),
            "above_start": bool(ours is not None and start is not None and ours > start)}


def run_case(name: str, case: dict, seconds: float, out: Path, steps: int | None = None,
             method: dict | None = None, tutorial: bool = True) -> dict:
    """Fit one case with pbrfit and with the tutorial loop, each for ``seconds``; return its record.
    ``steps``: pbrfit runs that many steps instead (a loaded machine changes only the seconds), and the
    tutorial loop runs for the seconds pbrfit took."""
    from fitting import config_from_dict, fit
    from fitting.baseline import baseline_fit

    table = case_table(case, seconds, steps, method)
    budget = f"{steps} pbrfit steps, the tutorial loop for as long" if steps else f"{seconds:g} s per method"
    print(f"\n== {name}: {case['title']} ({budget})", flush=True)
    t0 = time.perf_counter()
    ours = fit(config_from_dict(table), out / name, overwrite=True)
    report = ours.report
    setup = time.perf_counter() - t0 - report["seconds"]
    print(f"pbrfit: {ours.status}, {report['iterations']} steps in {report['seconds']:.1f} s "
          f"(set-up, targets, compile and outputs {setup:.1f} s)", flush=True)
    if steps:
        seconds = report["seconds"]
    if tutorial:
        base = baseline_fit(config_from_dict(table), seconds)
        print(f"tutorial loop: {base['steps']} steps in {base['seconds']:.1f} s", flush=True)
    else:  # a variant of the method, set against the default's run, which has the loop's figures
        base = {"steps": None, "seconds": None, "final": {}}
    params = {pname: param_record(entry, base["final"].get(pname))
              for pname, entry in report["params"].items() if "rmse_seen" in entry}
    psnr = [v for v in report.get("held_out_psnr", {}).values() if number(v) is not None]
    return {"title": case["title"], "kind": case["kind"], "config": _printable(case["config"]),
            "seconds": seconds, "status": ours.status, "message": ours.message,
            "pbrfit": {"steps": report["iterations"], "seconds": report["seconds"],
                       "held_out_psnr": sum(psnr) / len(psnr) if psnr else None},
            "baseline": {"steps": base["steps"], "seconds": base["seconds"]},
            "folder": portable(str((out / name).resolve())), "params": params}


def portable(value):
    """``value`` with this machine's paths written relative: ``<assets>/...`` under the shared assets,
    relative to the repository under it (so the record reads the same on any checkout)."""
    from scenes.assets import assets_dir

    if isinstance(value, dict):
        return {k: portable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable(v) for v in value]
    if isinstance(value, str):
        assets = assets_dir()
        for root, name in ((assets, "<assets>"), (ROOT, None)):
            if root is not None and value.startswith(str(root) + os.sep):
                rest = value[len(str(root)) + 1:]
                return f"{name}/{rest}" if name else rest
    return value


def _printable(config: dict) -> dict:
    """The case's config as JSON can hold it (a scene function by its name, paths made portable)."""
    def clean(value):
        if callable(value):
            return f"<{getattr(value, '__qualname__', 'function')}>"
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        return value
    return portable(clean(config))


# ---------------------------------------------------------------- the table
def _fmt(value, digits: int = 3, percent: bool = False) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.0f}%" if percent else f"{value:.{digits}f}"


COLUMNS = ("case", "param", "start", "seen", "identifiable", "ident. %", "wide by", "calib.", "model", "seconds",
           "tutorial", "ratio", "")


def _wide_by(p: dict) -> str:
    """The term that keeps most of the seen texels that are not identifiable so, and their share of the seen
    (``report.json``'s ``unidentifiable_by``); empty where the record has none (an older record, or none wide)."""
    causes = p.get("unidentifiable_by") or {}
    if not causes:
        return ""
    cause = max(causes, key=causes.get)
    share = 100 * causes[cause]
    return f"{cause.replace('_', ' ')} {share:.0f}%" if share >= 0.5 else f"{cause.replace('_', ' ')} <1%"


def table_rows(records: dict) -> list[tuple]:
    rows = []
    for name, rec in records.items():
        if "error" in rec:
            rows.append((name, "-", "failed: " + rec["error"][:60], *[""] * (len(COLUMNS) - 3)))
            continue
        for pname, p in rec["params"].items():
            flags = []
            if p["above_start"]:
                flags.append("above start")
            if rec["status"] != "completed":
                flags.append(rec["status"])
            rows.append((name, pname, _fmt(p["rmse_initial"]), _fmt(p["rmse_seen"]), _fmt(p["rmse_identifiable"]),
                         _fmt(p["identifiable_fraction"], percent=True), _wide_by(p),
                         _fmt(p["calibration"], percent=True),
                         _model_text(p), f"{rec['pbrfit']['seconds']:.0f}", _fmt(p["baseline_rmse"]),
                         ratio_text(p["ratio"]), ", ".join(flags)))
    return rows


#: Above this, a ratio is printed as a bound: it says pbrfit's error is nought (a value held exactly at a truth that
#: is its start), and its digits would only be the float's rounding (the record keeps the number).
RATIO_SHOWN = 1000.0


def ratio_text(ratio) -> str:
    if ratio is None:
        return _fmt(None)
    return f">{RATIO_SHOWN:.0f}x" if ratio > RATIO_SHOWN else f"{_fmt(ratio, 1)}x"


def _model_text(p: dict) -> str:
    """The chosen model; a map with the ladder level it holds (``map 16x16``) where the record says."""
    level = p.get("map_level")
    if p["model"] == "map" and level:
        return f"map {level[0]}x{level[1]}"
    return p["model"] or "n/a"


def tally(records: dict) -> dict:
    """The rows (case, parameter) against the issue's targets: how many are ahead of the tutorial loop and 3x or
    more below it, end above their start, meet the identifiable RMSE (of those that have identifiable texels), the
    calibration and the identifiable fraction; each {"met": n, "of": m}."""
    rows = [p for rec in records.values() if "params" in rec for p in rec["params"].values()]

    def count(values, test):
        values = [v for v in values if v is not None]
        return {"met": sum(1 for v in values if test(v)), "of": len(values)}

    return {"ahead": count([p.get("ratio") for p in rows], lambda r: r > 1.0),
            "ratio": count([p.get("ratio") for p in rows], lambda r: r >= TARGETS["ratio"]),
            "above_start": count([p.get("above_start") for p in rows], bool),
            "rmse_identifiable": count([p.get("rmse_identifiable") for p in rows],
                                       lambda r: r <= TARGETS["rmse_identifiable"]),
            "calibration": count([p.get("calibration") for p in rows], lambda c: c >= TARGETS["calibration"]),
            "identifiable_fraction": count([p.get("identifiable_fraction") for p in rows],
                                           lambda f: f >= TARGETS["identifiable_fraction"])}


def print_table(records: dict):
    rows = [COLUMNS] + table_rows(records)
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(COLUMNS))]
    for i, row in enumerate(rows):
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))
    t = tally(records)
    print(f"\nagainst the targets: ahead of the tutorial loop {t['ahead']['met']} of {t['ahead']['of']}, "
          f"{TARGETS['ratio']:g}x or more {t['ratio']['met']}; above the start {t['above_start']['met']} of "
          f"{t['above_start']['of']}; identifiable RMSE <= {TARGETS['rmse_identifiable']:g} "
          f"{t['rmse_identifiable']['met']} of {t['rmse_identifiable']['of']}; calibration >= "
          f"{TARGETS['calibration']:.0%} {t['calibration']['met']} of {t['calibration']['of']}; identifiable "
          f">= {TARGETS['identifiable_fraction']:.0%} {t['identifiable_fraction']['met']} of "
          f"{t['identifiable_fraction']['of']}")


def markdown_table(records: dict) -> str:
    """The table as Markdown (for docs/fitting.md)."""
    lines = ["| " + " | ".join(c or "note" for c in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in table_rows(records)]
    return "\n".join(lines)


# ---------------------------------------------------------------- the chart
def chart(records: dict, path: Path, seconds_note: str, title: str = "every case with the method's defaults"):
    """Per case and parameter, three bars: the error at the start, pbrfit's and the tutorial loop's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = [(f"{name}: {pname}", p) for name, rec in records.items() if "params" in rec
            for pname, p in rec["params"].items()]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(9, 0.42 * len(rows) + 1.6))
    y = np.arange(len(rows))[::-1]
    for offset, key, label, colour in ((0.27, "rmse_initial", "start", "#bbbbbb"),
                                       (0.0, "rmse_seen", "pbrfit", "C0"),
                                       (-0.27, "baseline_rmse", "tutorial loop, equal time", "C1")):
        values = [p[key] if p[key] is not None else 0.0 for _, p in rows]
        ax.barh(y + offset, values, height=0.26, color=colour, label=label)
    ax.axvline(TARGETS["rmse_identifiable"], color="k", lw=0.8, ls=":", label="target 0.05")
    ax.set_yticks(y, [label for label, _ in rows], fontsize=7)
    ax.set_xlabel("map RMSE over seen texels (heights: mean removed, over their range)")
    ax.set_title(f"pbrfit corpus, {title}\n{seconds_note}", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------- the run
def choose_cases(names: str | None) -> list[str]:
    known = list(corpus_cases.cases())
    if not names:
        return known
    chosen = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in chosen if n not in known]
    if unknown or not chosen:
        raise UsageError(f"--cases: no case {unknown[0]!r}; the cases are: {', '.join(known)}" if unknown
                         else "--cases: name at least one case")
    return chosen


def write_results(results: Path, data: dict, records: dict):
    results.mkdir(parents=True, exist_ok=True)
    data = dict(data, against_targets=tally(records))
    tmp = results / "corpus.json.tmp"
    tmp.write_text(json.dumps(data, indent=1, default=str, allow_nan=False))
    tmp.replace(results / "corpus.json")
    write_chart(results, data)


def write_chart(results: Path, data: dict):
    """``corpus.png`` from a run's record (``data`` as in corpus.json)."""
    method = beyond_defaults(data.get("method_options"))
    title = ("every case with the method's defaults" if not method else
             "every case with the defaults but " + ", ".join(f"fit.{k} = {v}" for k, v in method.items()))
    chart(data["cases"], results / "corpus.png", chart_note(data), title)


def chart_note(data: dict) -> str:
    """The chart's subtitle: the budget or step counts, the machine, and where the tutorial loop's figures come from."""
    note = f"{data['seconds_per_case']:g} s per case and method, {data['machine']}"
    cases = [rec for rec in data["cases"].values() if "params" in rec]
    commands = [rec.get("command") or data["command"] for rec in cases] or [data["command"]]
    commands = [c for command in commands for c in (command if isinstance(command, list) else [command])]
    if commands and all(command and " --steps " in command for command in commands):
        note = f"each case at a fixed step count (see its command), {data['machine']}"
    if cases and all(rec.get("baseline", {}).get("steps") is None for rec in cases):
        note += "; the tutorial loop not run"
    elif data.get("tutorial_from"):
        # Each row's loop comes from the record it names (``baseline.source``), or from the row's own run.
        sources = list(dict.fromkeys(Path(rec["baseline"]["source"]).name for rec in cases
                                     if rec.get("baseline", {}).get("source")))
        if any(rec.get("baseline", {}).get("steps") is not None and not rec["baseline"].get("source")
               for rec in cases):
            sources.append("the cases' own runs")
        note += f"\nthe tutorial loop at {data['seconds_per_case']:g} s from {', '.join(sources)}"
    for option, what in (data.get("unaffected") or {}).items():
        if what.get("cases"):
            note += (f"\n{len(what['cases'])} cases from runs of another fit.{option}, which cannot change them "
                     f"({what['why']})")
    return note


#: Fit-table fields that are the case's (what it fits, from where, within which ranges) or the budget's: a method's
#: variant (``--fit``) may not set them.
CASE_OR_BUDGET = ("params", "init", "ranges", "seconds", "iterations")
#: Fit-table fields that are not the method's: those, and how the fit reports its progress.
NOT_METHOD = CASE_OR_BUDGET + ("progress",)


def fit_defaults() -> dict:
    """Every field of the fit table with this code's default (a factory's value for those built by one)."""
    from fitting.config import FitSettings

    return {f.name: f.default_factory() if f.default is dataclasses.MISSING else f.default
            for f in dataclasses.fields(FitSettings)}


def method_settings(options: dict | None, changed: dict | None = None) -> dict:
    """Every method field of the fit table as this run fits with it: this code's defaults with ``options`` over
    them, and each module constant ``changed`` by ``--set`` ({name: {"was", "now"}}, ``records.override``) at its
    value. Recorded with a run (``method``) so that a merge compares what the runs fitted with, not only the options
    they named: a default that changes between two runs changes the method though neither named it."""
    settings = {name: value for name, value in fit_defaults().items() if name not in NOT_METHOD}
    settings.update(options or {})
    settings.update({name: change["now"] for name, change in (changed or {}).items()})
    return settings


def code_version() -> str | None:
    """The checkout's commit (``-dirty`` with uncommitted changes to tracked files), or None outside a git checkout."""
    import subprocess

    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "") if commit else None


def beyond_defaults(method: dict | None) -> dict:
    """The options of ``method`` that differ from the fit table's defaults of this code (a variant run before a
    default changed to its value is a run at the defaults now)."""
    defaults = fit_defaults()
    return {k: v for k, v in (method or {}).items() if k not in defaults or defaults[k] != v}


def with_tutorial_from(data: dict, path: Path) -> dict:
    """``data`` (a merged record) with the tutorial loop's figures of each case that ran without it taken from the
    run recorded at ``path`` (same cases, same budget per case); raises ``UsageError`` naming what is missing."""
    try:
        source = json.loads(Path(path).read_text())
        source_cases, budget = source["cases"], float(source["seconds_per_case"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise UsageError(f"--tutorial-from: {path}: not a corpus record ({type(error).__name__}: {error})") from error
    if budget != float(data["seconds_per_case"]):
        raise UsageError(f"--tutorial-from: {path}: its budget is {budget:g} s per case, the merged runs' "
                         f"{float(data['seconds_per_case']):g} s")
    where = portable(str(Path(path).resolve()))
    cases = {}
    for name, record in data["cases"].items():
        if "params" not in record or record.get("baseline", {}).get("steps") is not None:
            cases[name] = record
            continue
        theirs = source_cases.get(name, {})
        if theirs.get("baseline", {}).get("steps") is None:
            raise UsageError(f"--tutorial-from: {path}: case {name!r} has no tutorial loop's figures")
        params = {}
        for pname, p in record["params"].items():
            base = number(theirs.get("params", {}).get(pname, {}).get("baseline_rmse"))
            ours = p.get("rmse_seen")
            params[pname] = dict(p, baseline_rmse=base, ratio=ratio_of(base, ours))
        cases[name] = dict(record, params=params, baseline=dict(theirs["baseline"], source=where))
    return dict(data, cases=cases, tutorial_from={"file": where, "command": source.get("command")})


#: Method options a merge may let differ between runs (``--unaffected``), each with what shows that a case is
#: fitted alike either way: fit.islands leaves a map whose meshes form one UV island to the plain resampling.
UNAFFECTED = {"islands": "every fitted map of the case lies on one UV island"}


def merge(paths: list[Path], unaffected: tuple = ()) -> dict:
    """One record from several runs' ``corpus.json`` (a protocol too long for one sitting run in parts), in order:
    a case in several runs is taken from the last, and a record of ``benchmarks/corpus_reanalyse.py`` (the same
    fits analysed again) replaces the figures it gives (model, errors, identifiable fraction, calibration) of the
    cases merged before it. The runs must share their budget per case and the settings they fitted with (``method``,
    recorded by every run since; older records, which hold only the options they named, merge only among
    themselves); the cases come in the corpus's order, each
    with the command that measured it (``command``) and the one that analysed it again (``analysis``), and
    ``merged_from`` names every source.

    ``unaffected`` names options of ``UNAFFECTED`` in which the runs may differ: the cases they would change must
    then all come from runs of one variant, whose settings the record takes, and the record's ``unaffected``
    lists the cases taken from the other runs, checked from each case's scene to be fitted alike either way."""
    sources, cases, budgets, source_of = [], {}, {}, {}
    for path in map(Path, paths):
        try:
            data = json.loads(path.read_text())
            records = data["cases"]
            reanalysis = data.get("benchmark") == "corpus_reanalyse"
            if not reanalysis:
                budgets[path] = float(data["seconds_per_case"])
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise UsageError(f"--merge: {path}: not a corpus record ({type(error).__name__}: {error})") from error
        sources.append((path, data))
        if not reanalysis:
            # A merged record's cases keep the command that measured each (a run's take the run's).
            cases.update({name: dict(record, command=record.get("command") or data.get("command"))
                          for name, record in records.items()})
            source_of.update({name: path for name in records})
            continue
        for name, done in records.items():
            if name not in cases:
                raise UsageError(f"--merge: {path}: case {name!r} is in none of the runs merged before it")
            cases[name] = dict(cases[name], params=_reanalysed(cases[name]["params"], done.get("after", {})),
                               analysis=data.get("command"))
    if len(set(budgets.values())) > 1:
        raise UsageError("--merge: the runs have different budgets per case ("
                         + ", ".join(f"{path}: {seconds:g} s" for path, seconds in budgets.items()) + ")")
    if not budgets:
        raise UsageError("--merge: no corpus run among the files, only reanalyses")
    runs_of = [(path, data) for path, data in sources if path in budgets]
    method_record = _merged_method(runs_of, source_of, unaffected)
    order = list(corpus_cases.cases())
    ordered = {name: cases[name] for name in sorted(cases, key=lambda n: order.index(n) if n in order else len(order))}
    runs = [data for _, data in runs_of]
    machines = sorted({data.get("machine", "?") for data in runs})
    return {"benchmark": "corpus", "command": [data.get("command") for data in runs],
            "merged_from": [{"file": portable(str(path.resolve())), "command": data.get("command"),
                             "cases": list(data["cases"])} for path, data in sources],
            "machine": machines[0] if len(machines) == 1 else machines, "mitsuba": runs[0].get("mitsuba"),
            "seconds_per_case": next(iter(budgets.values())),
            "full_budget": runs[0].get("full_budget", corpus_cases.SECONDS), "targets": TARGETS,
            "skipped": sorted({n for data in runs for n in data.get("skipped", [])} - set(cases)), "cases": ordered,
            **method_record,
            **({"commit": commits} if (commits := _commits(runs_of)) else {})}


def _commits(runs_of: list) -> list:
    """The commits the runs were made at, sorted, each once: a run's one, a merged record's list of them."""
    found = set()
    for _, data in runs_of:
        commit = data.get("commit")
        found.update(commit if isinstance(commit, list) else [commit] if commit else [])
    return sorted(found)


def _merged_method(runs_of: list, source_of: dict, unaffected: tuple) -> dict:
    """The merged record's method fields (``method_options``, ``method``, ``unaffected``) from its runs, or a
    ``UsageError`` where the runs fit with different methods (see ``merge``)."""
    for name in unaffected:
        if name not in UNAFFECTED:
            raise UsageError(f"--unaffected {name}: not an option a merge can check (known: {', '.join(UNAFFECTED)})")
    # Runs that record their settings (``method``) are compared by them; older records only by the options they
    # named, which hides a default changed between them, so the two kinds do not mix.
    recorded = [path for path, data in runs_of if "method" in data]
    if recorded and len(recorded) < len(runs_of):
        older = next(path for path, data in runs_of if "method" not in data)
        raise UsageError(f"--merge: {recorded[0]} records the settings it fitted with and {older} does not (a run "
                         "from before they were recorded, whose defaults may differ): rerun it with this code")
    field = "method" if recorded else "method_options"
    variant = {path: dict(data.get(field) or {}) for path, data in runs_of}

    def differ(a: dict, b: dict, ignore=()) -> list:
        return sorted(k for k in set(a) | set(b) if k not in ignore and a.get(k) != b.get(k))

    def describe(a: dict, b: dict, keys) -> str:
        def shown(options, k):
            return repr(options[k]) if k in options else "the default"

        return ", ".join(f"{k} = {shown(a, k)} / {shown(b, k)}" for k in keys)

    touched, home, compare = {}, runs_of[0][0], (lambda options: options)
    if unaffected:
        # The cases the options could change come from runs of one variant (older records: the same named
        # options; a default changed between them is not seen, which is why every other case is listed).
        touched = {name: path for name, path in source_of.items() if _affected(name, unaffected)}
        if len({json.dumps(variant[path], sort_keys=True) for path in touched.values()}) > 1:
            raise UsageError(f"--merge: the cases {', '.join(sorted(touched))} would change with "
                             f"{', '.join(unaffected)} and come from runs of different variants")
        home = touched[next(iter(touched))] if touched else home
        if not recorded:  # older records name options against the defaults of their day: compare today's
            compare = beyond_defaults
    chosen = variant[home]
    for path, theirs in variant.items():
        if keys := differ(compare(chosen), compare(theirs), ignore=unaffected):
            beyond = f" beyond {', '.join(unaffected)}" if unaffected else ""
            raise UsageError(f"--merge: the runs fit with different {'settings' if recorded else 'method options'}"
                             f"{beyond} ({home} against {path}: {describe(chosen, theirs, keys)})")
    others = sorted(name for name, path in source_of.items() if path not in set(touched.values()))
    out = {}
    if recorded:
        out["method"] = chosen
    elif chosen:
        out["method_options"] = chosen
    if unaffected:
        out["unaffected"] = {name: {"why": UNAFFECTED[name], "cases": others} for name in unaffected}
    return out


def _affected(case: str, options: tuple) -> bool:
    """Whether ``options`` (names of ``UNAFFECTED``) could change how ``case`` is fitted, from its scene."""
    from fitting import config_from_dict
    from fitting.problem import uv_island_counts

    build = corpus_cases.cases().get(case)
    spec = build() if build else None
    if spec is None:
        raise UsageError(f"--unaffected: case {case!r} cannot be built here (not in the corpus, or its asset is "
                         "absent), so whether it is affected cannot be checked")
    if "islands" in options:
        table = {name: dict(value) for name, value in spec["config"].items()}
        return max(uv_island_counts(config_from_dict(table)).values(), default=1) > 1
    return True


def _reanalysed(params: dict, after: dict) -> dict:
    """A case's parameter records with a reanalysis's figures in place (the ratio and the flag follow them)."""
    out = {}
    for name, p in params.items():
        p = dict(p, **{k: v for k, v in after.get(name, {}).items() if k != "regions"})
        ours, base, start = p["rmse_seen"], p["baseline_rmse"], p["rmse_initial"]
        p.update(ratio=ratio_of(base, ours),
                 above_start=bool(ours is not None and start is not None and ours > start))
        out[name] = p
    return out


def method_options(items: list[str]) -> dict:
    """``--fit NAME=VALUE`` items as {name: value}, each checked against the fit table's fields."""
    import tomllib

    from fitting.config import FitSettings

    known = {f.name for f in dataclasses.fields(FitSettings)}
    options = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip().removeprefix("fit.")
        if not sep or not name:
            raise UsageError(f"--fit {item!r}: expected NAME=VALUE, e.g. detail_release=0.25")
        if name not in known:
            raise UsageError(f"--fit {item!r}: the fit table has no option {name!r}")
        if name in CASE_OR_BUDGET:
            raise UsageError(f"--fit {item!r}: {name} is the case's or the budget's, not the method's")
        try:
            options[name] = tomllib.loads(f"value = {text.strip()}")["value"]
        except tomllib.TOMLDecodeError as error:
            raise UsageError(f"--fit {item!r}: {text.strip()!r} is not a TOML value ({error})") from None
    return options


def parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", help="comma-separated case names (default: all)")
    parser.add_argument("--seconds", type=float, help=f"budget per case and method (default {corpus_cases.SECONDS:g})")
    parser.add_argument("--steps", type=int, help="a step count for pbrfit instead of the seconds (the tutorial "
                        "loop then runs for the seconds pbrfit took)")
    parser.add_argument("--out", default=str(OUT), help="the fits' output folders (one per case)")
    parser.add_argument("--results", default=str(RESULTS), help="where corpus.json and corpus.png go")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument("--merge", nargs="+", metavar="JSON", help="write one corpus.json and corpus.png from "
                        "earlier runs' records, in order (a case in several, from the last; a corpus_reanalyse.py "
                        "record replaces the figures of the cases merged before it) and print its table; fits nothing")
    parser.add_argument("--unaffected", action="append", default=[], metavar="OPTION",
                        help="with --merge: a method option the runs may differ in, where it cannot change the cases "
                        f"taken from the other variant ({'; '.join(f'{k}: {v}' for k, v in UNAFFECTED.items())}; "
                        "checked from each case's scene)")
    parser.add_argument("--tutorial-from", metavar="JSON", help="with --merge: the tutorial loop's figures of the "
                        "cases run without it (--no-tutorial), from this run of the same cases and budget")
    parser.add_argument("--fit", action="append", default=[], metavar="NAME=VALUE",
                        help="a [fit] option of a variant of the method, set for every case alike (a TOML value, "
                        "e.g. detail_release=0.25; repeatable); the headline runs without it")
    parser.add_argument("--no-tutorial", action="store_true", help="skip the tutorial loop (a variant of the "
                        "method set against the default's run, which has the loop's figures)")
    parser.add_argument("--set", action="append", default=[], metavar="MODULE.NAME=VALUE",
                        help="a module constant of the method changed for every case alike (an experiment that is no "
                        "[fit] option, e.g. fitting.problem.LEVELS_BEYOND_VIEWS=1; repeatable): recorded with the "
                        "run's settings, so that a merge never mixes it with runs without it")
    args = parser.parse_args(argv)
    args.method = method_options(args.fit)
    if args.tutorial_from and not args.merge:
        raise UsageError("--tutorial-from: only with --merge (a run of its own measures the loop)")
    if args.unaffected and not args.merge:
        raise UsageError("--unaffected: only with --merge (a run fits every case with one method)")
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UsageError(f"--seconds: must be a positive number of seconds, got {args.seconds:g}")
    return args


def main(argv=None) -> int:
    try:
        args = parse(argv)
        names = choose_cases(args.cases)
    except UsageError as error:
        print(f"pbrfit: error: {error}", file=sys.stderr)
        return 2
    if args.merge:
        try:
            data = merge([Path(p) for p in args.merge], tuple(args.unaffected))
            if args.tutorial_from:
                data = with_tutorial_from(data, Path(args.tutorial_from))
        except UsageError as error:
            print(f"pbrfit: error: {error}", file=sys.stderr)
            return 2
        write_results(Path(args.results), data, data["cases"])
        print_table(data["cases"])
        print(f"\nmerged {len(args.merge)} runs; wrote {Path(args.results) / 'corpus.json'} and corpus.png")
        return 0
    if args.list:
        for name, build in corpus_cases.cases().items():
            case = build()
            print(f"{name:34s} {case['title'] if case else '(asset absent: skipped)'}")
        return 0
    import mitsuba as mi

    seconds = args.seconds or corpus_cases.SECONDS
    machine = f"{os.cpu_count()}-core CPU ({platform.processor() or platform.machine()}), {mi.variant()}"
    command = "python benchmarks/corpus.py" + "".join(
        f" {flag} {value}" for flag, value in (("--cases", args.cases), ("--seconds", args.seconds),
                                                 ("--steps", args.steps)) if value) + "".join(
        f" --fit {item}" for item in args.fit) + "".join(f" --set {item}" for item in args.set) + (
        " --no-tutorial" if args.no_tutorial else "")
    changed = dict(override(item) for item in args.set)  # applied here, before any case is built
    records, skipped = {}, []
    data = {"benchmark": "corpus", "command": command, "machine": machine, "mitsuba": mi.__version__,
            "seconds_per_case": seconds, "full_budget": corpus_cases.SECONDS, "targets": TARGETS,
            "skipped": skipped, "cases": records, "method": method_settings(args.method, changed),
            "commit": code_version()}
    if changed:
        data["changed"] = changed
    if args.method:
        data["method_options"] = args.method
    for name in names:
        case = corpus_cases.cases()[name]()
        if case is None:
            skipped.append(name)
            print(f"\n== {name}: skipped (shared asset missing)", flush=True)
            continue
        try:
            records[name] = run_case(name, case, seconds, Path(args.out), args.steps, args.method,
                                     tutorial=not args.no_tutorial)
        except Exception as error:  # noqa: BLE001  (one failing case must not lose the others' figures)
            first = " ".join(str(error).split()) or type(error).__name__
            cause = error.__cause__ or error.__context__
            if cause is not None:  # Dr.Jit's loops wrap the real error: "encountered an exception (see above)"
                first += f" (caused by {type(cause).__name__}: {' '.join(str(cause).split())})"
            records[name] = {"title": case["title"], "kind": case["kind"], "error": f"{type(error).__name__}: {first}"}
            print(f"{name}: failed: {records[name]['error']}", flush=True)
        write_results(Path(args.results), data, records)
    print()
    print_table(records)
    if skipped:
        print(f"skipped (asset missing): {', '.join(skipped)}")
    print(f"\nmachine: {machine}; wrote {Path(args.results) / 'corpus.json'} and corpus.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
