"""A study's charts and page: the Pareto fronts (error against seconds), the stability atlas, a table.

``write_page(study, out, table)`` writes ``pareto.png``, ``stability.png`` and
``index.html`` into ``out``. ``failures(table)`` classifies each finished run:
a failure is an error, a timeout, a diverged fit, a non-finite map error, a map
error above its start, or an error above twice the best method's at the same
setting (same grid values and seed).
"""
from __future__ import annotations

import html
import math
from pathlib import Path

import numpy as np

#: Statuses that carry no result yet (the run did not finish): left out of the charts.
UNFINISHED = ("pending", "interrupted")
#: "Twice the best method's error at that setting" (the issue's rule).
BEST_FACTOR = 2.0


def failures(table, axes: list):
    """A copy of ``table`` with a ``failure`` column: "" for a sound run, else the reason."""
    import pandas as pd

    frame = table.copy()
    error = frame["error"] if "error" in frame.columns else np.full(len(frame), np.nan)
    start = frame["error_initial"] if "error_initial" in frame.columns else np.full(len(frame), np.nan)
    frame["error"] = np.asarray(error, dtype=float)
    frame["error_initial"] = np.asarray(start, dtype=float)
    setting = [c for c in axes + ["seed"] if c in frame.columns]
    finished = ~frame["status"].isin(UNFINISHED)
    sound = finished & (frame["status"] == "completed") & np.isfinite(frame["error"])
    # One text key per setting; an axis a run does not vary (design = "axes") is empty, the same for all.
    keys = pd.Series(["|".join(str(v) for v in values) for values in frame[setting].itertuples(index=False)]
                     if setting else [""] * len(frame), index=frame.index)
    best = frame["error"].where(sound).groupby(keys).transform("min")
    reasons = []
    for i in range(len(frame)):
        row = frame.iloc[i]
        if not finished.iloc[i]:
            reasons.append(None)
        elif row["status"] != "completed":
            reasons.append(str(row["status"]))
        elif not math.isfinite(row["error"]):
            reasons.append("non-finite")
        elif math.isfinite(row["error_initial"]) and row["error"] > row["error_initial"]:
            reasons.append("above its start")
        elif math.isfinite(best.iloc[i]) and row["error"] > BEST_FACTOR * best.iloc[i]:
            reasons.append("over 2x the best")
        else:
            reasons.append("")
    frame["failure"] = reasons
    return frame


def pareto_front(seconds, error) -> list:
    """Indices of the non-dominated points (no other point is both faster and at least as accurate), by time."""
    order = sorted((s, e, i) for i, (s, e) in enumerate(zip(seconds, error)) if math.isfinite(s) and math.isfinite(e))
    front, best = [], math.inf
    for s, e, i in order:
        if e < best:
            front.append(i)
            best = e
    return front


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pareto_chart(frame, path: Path, title: str = "") -> None:
    """Map error against seconds, every run a point, one front per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for k, (method, group) in enumerate(frame[~frame["failure"].isna()].groupby("method", sort=False)):
        colour = f"C{k}"
        ok = group[np.isfinite(group["error"]) & np.isfinite(group["seconds"])]
        failed = ok[ok["failure"] != ""]
        ax.scatter(ok["seconds"], ok["error"], s=18, color=colour, alpha=0.6, label=f"{method} ({len(group)} runs)")
        if len(failed):
            ax.scatter(failed["seconds"], failed["error"], s=40, facecolors="none", edgecolors=colour, marker="s")
        idx = pareto_front(list(ok["seconds"]), list(ok["error"]))
        if idx:
            pts = ok.iloc[idx]
            ax.step(pts["seconds"], pts["error"], where="post", color=colour, lw=1.6)
    ax.set_xlabel("seconds (the fit's loop, compilation excluded)")
    ax.set_ylabel("map error (mean RMSE over the fitted parameters)")
    if (frame["error"] > 0).any():
        ax.set_yscale("log")
    ax.set_title(title or "speed against accuracy (squares: runs counted as failures)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def stability_rows(frame, axes: list) -> list:
    """Per axis, method and value: (axis, method, value, runs, median error, failure rate)."""
    finished = frame[~frame["failure"].isna()]
    out = []
    for axis in axes:
        # Under design = "axes" an axis's runs are those that vary it; under "product", all of them.
        sub = finished[finished["axis"] == axis] if "axis" in finished and finished["axis"].notna().any() else finished
        for method, group in sub.groupby("method", sort=False):
            for value in _ordered(sub[axis]):
                cell = group[group[axis].astype(str) == str(value)]
                if not len(cell):
                    continue
                errors = cell["error"][np.isfinite(cell["error"]) & (cell["status"] == "completed")]
                out.append({"axis": axis, "method": method, "value": value, "runs": len(cell),
                            "median_error": float(errors.median()) if len(errors) else float("nan"),
                            "failure_rate": float((cell["failure"] != "").mean())})
    return out


def _ordered(series) -> list:
    seen = []
    for v in series:
        if v is not None and not (isinstance(v, float) and math.isnan(v)) and v not in seen:
            seen.append(v)
    return seen


def stability_chart(rows: list, axes: list, path: Path, per_row: int = 5) -> None:
    """For each axis: median error (upper panel) and failure rate (lower) against its values, a line per method.

    The axes wrap after ``per_row`` columns, each one a pair of panels.
    """
    plt = _plt()
    axes = [a for a in axes if any(r["axis"] == a for r in rows)] or ["(none)"]
    columns = min(per_row, len(axes))
    bands = -(-len(axes) // columns)
    fig, grid = plt.subplots(2 * bands, columns, figsize=(3.2 * columns, 5.0 * bands), squeeze=False)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for j in range(bands * columns):
        top, bottom = grid[2 * (j // columns), j % columns], grid[2 * (j // columns) + 1, j % columns]
        if j >= len(axes):
            top.axis("off")
            bottom.axis("off")
            continue
        axis = axes[j]
        values = list(dict.fromkeys(r["value"] for r in rows if r["axis"] == axis))
        for k, method in enumerate(methods):
            mine = {r["value"]: r for r in rows if r["axis"] == axis and r["method"] == method}
            x = [i for i, v in enumerate(values) if v in mine]
            top.plot(x, [mine[values[i]]["median_error"] for i in x], "o-", color=f"C{k}", label=method)
            bottom.plot(x, [mine[values[i]]["failure_rate"] for i in x], "s--", color=f"C{k}")
        for panel in (top, bottom):
            panel.set_xticks(range(len(values)))
            panel.set_xticklabels([_short(v) for v in values], rotation=30, fontsize=7, ha="right")
            panel.grid(alpha=0.3)
        top.set_title(axis, fontsize=8)
        bottom.set_ylim(-0.05, 1.05)
        if any(r["median_error"] > 0 for r in rows if r["axis"] == axis):
            top.set_yscale("log")
        if j % columns == 0:
            top.set_ylabel("median map error")
            bottom.set_ylabel("failure rate")
    if grid[0, 0].get_legend_handles_labels()[0]:
        grid[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _short(value, width: int = 18) -> str:
    text = f"{value:g}" if isinstance(value, float) else str(value)
    return text if len(text) <= width else text[:width - 1] + "…"


def _html_table(frame, columns) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = []
    for _, row in frame[columns].iterrows():
        cells = []
        for c in columns:
            v = row[c]
            text = "" if v is None or (isinstance(v, float) and math.isnan(v)) else (
                f"{v:.4g}" if isinstance(v, float) else str(v))
            cells.append(f"<td>{html.escape(text)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def write_page(study, out: Path, table) -> Path:
    """``pareto.png``, ``stability.png``, ``stability.csv`` and ``index.html`` in ``out``."""
    import pandas as pd

    out = Path(out)
    frame = failures(table, study.axes)
    pareto_chart(frame, out / "pareto.png", title=f"{study.path.name}: error against seconds")
    rows = stability_rows(frame, study.axes)
    stability_chart(rows, study.axes, out / "stability.png")
    pd.DataFrame(rows, columns=["axis", "method", "value", "runs", "median_error", "failure_rate"]).to_csv(
        out / "stability.csv", index=False)
    summary = []
    for method, group in frame.groupby("method", sort=False):
        finished = group[~group["failure"].isna()]
        summary.append({"method": method, "runs": len(group), "finished": len(finished),
                        "failed": int((finished["failure"] != "").sum()),
                        "median error": float(finished["error"].median()) if len(finished) else float("nan"),
                        "median seconds": float(finished["seconds"].median()) if len(finished) else float("nan")})
    summary = pd.DataFrame(summary)
    columns = [c for c in ["id", "method", "seed"] + study.axes + [
        "status", "failure", "error", "error_identifiable", "error_initial", "seconds", "iterations", "held_out_psnr",
        "worker", "message"] if c in frame.columns]
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(study.path.name)}</title>
<style>body{{font-family:sans-serif;margin:1.5em}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px}} img{{max-width:100%}}</style></head><body>
<h1>Study {html.escape(study.path.name)}</h1>
<p>{len(frame)} runs ({html.escape(study.design)} design over {len(study.axes)} axes, methods:
{html.escape(', '.join(study.methods))}). Map error: the mean over the fitted parameters of each one's RMSE
over the seen texels, the same measure for every method (the identifiable part: error_identifiable). A failure: an error, a timeout, a
diverged fit, a non-finite error, an error above its start, or above twice the best method's at the same
setting.</p>
{_html_table(summary, list(summary.columns))}
<h2>Speed against accuracy</h2><img src="pareto.png">
<h2>Stability</h2><img src="stability.png">
<h2>Runs</h2>{_html_table(frame, columns)}
<p>Tables: <a href="results.parquet">results.parquet</a>, <a href="results.csv">results.csv</a>,
<a href="stability.csv">stability.csv</a>; each run's outputs in runs/&lt;id&gt;/.</p></body></html>"""
    (out / "index.html").write_text(page, encoding="utf-8")
    return out / "index.html"


__all__ = ["failures", "pareto_front", "pareto_chart", "stability_rows", "stability_chart", "write_page"]
