"""pbrfit's fitting method against the hand-written tutorial loop (issue 5), in one run.

Its cases set the method's options per case (the metalness sphere's and the height's ladders, the height's lighting):
they are extra rows, not the headline, which runs every case at the defaults (``benchmarks/corpus.py``).

Cases (the course's and Khronos' real assets; skipped with a note where absent):

(a) ``waterbottle``: WaterBottle's own roughness and metallic maps as truth, 8 views at 128², 120 s.
(b) ``metalness``: the course's ``metalnessmap.png`` as ``metalness`` on a ``phong`` sphere, 60 s.
(c) ``height``: the course's ``bumpmap.png`` as ``height`` under ``bump`` on a plane, 60 s, made observable
    (its 256-wide mip level under three coloured lights); ``height_course``: the full map under the course's
    one side light, where both methods stall (the height is seen only through its slopes: compared after
    removing the mean, divided by its range).

Both methods see the same scene, cameras, targets and metric (map RMSE over the texels the fitted views
see, at a common metric resolution); compilation is excluded from both clocks. Prints the figures and
writes ``docs/results/fit_vs_baseline.json``, ``docs/results/fit_vs_baseline.png`` (map error
against seconds, both methods, each case) and ``docs/results/fit_vs_baseline_maps.png`` (which texels:
truth, both answers, pbrfit's error and the coverage of each map, at the metric resolution).

    python benchmarks/fit_vs_baseline.py [--quick] [--cases waterbottle,metalness,height]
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

import materials  # noqa: E402,F401  (first: libLLVM and the variant)
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

import scenes  # noqa: E402
from fitting import config_from_dict, fit  # noqa: E402
from fitting.baseline import baseline_fit  # noqa: E402
from scenes.assets import asset  # noqa: E402

RESULTS = ROOT / "docs" / "results"

#: The issue's targets: RMSE over seen texels within the time budget.
TARGET_RMSE = 0.05
TARGET_RATIO = 3.0


def case_waterbottle():
    path = asset("models", "WaterBottle", "WaterBottle.gltf")
    if path is None:
        return None
    return {
        "title": "WaterBottle roughness + metallic (8 views, 128²)", "seconds": 120.0,
        "config": {
            "scene": {"scene_dict": lambda: scenes.load_gltf(path), "environment": "sky", "max_depth": 2},
            "target": {"views": 8, "resolution": 128, "spp": 64, "held_out": 2, "elevation": [-20, 50]},
            "fit": {"params": ["roughness", "metallic"], "metric_resolution": 64}},
    }


def case_metalness():
    path = asset("tp", "metalnessmap.png")
    if path is None:
        return None
    return {
        "title": "metalnessmap.png on a phong sphere", "seconds": 60.0,
        "config": {
            "scene": {"scene_dict": lambda: scenes.preset("phong_metalness", metalness=str(path)), "max_depth": 2},
            "target": {"views": 8, "resolution": 96, "spp": 64, "held_out": 2, "elevation": [-30, 50]},
            # The maze has no content below 32² (measured: levels 8-32 learn little) and its edges need 128²:
            # under this metric a perfect 64² map scores 0.10, a 128² one 0.04. Measured in 60 s: 0.111 with
            # the automatic 8-16-32-64 (6 pixels per texel allows 64²), 0.091-0.098 with 32-64-128, 0.083
            # with 64-128, 0.095 with 128² alone.
            "fit": {"params": ["metalness"], "metric_resolution": 64, "start_resolution": 64,
                    "max_resolution": 128}},
    }


#: The bump cases' views: six from above the plane (and one held out), close enough to see the relief.
PLANE_VIEWS = {"views": 6, "resolution": 128, "spp": 64, "held_out": 1, "placement": "upper", "up": [0, 0, 1],
               "elevation": [55, 85], "distance": 1.6}


def _mip_level(path, width):
    """A height map box-filtered to ``width`` texels across: the mip level a rasteriser samples at that size."""
    from fitting.resample import resize
    from scenes.images import read_image

    image = read_image(path)[..., 0]
    return resize(image, (max(2, round(width * image.shape[0] / image.shape[1])), width)).astype("float32")


def case_height():
    """The relief made observable: the 256-wide mip level (no sub-pixel grooves; at the preset's scale of 4
    per texel its slopes are 7x the full file's), under three coloured lights (shape from shading under one
    light is ill-posed). docs/fitting.md separates the three effects."""
    path = asset("tp", "bumpmap.png")
    if path is None:
        return None
    grey = np.full((2, 2, 3), 0.8, np.float32)
    return {
        "title": "bumpmap.png (256-wide mip) as height, photometric lights", "seconds": 60.0,
        "config": {
            "scene": {"scene_dict": lambda: scenes.preset("bump", height=_mip_level(path, 256), lighting="photometric",
                                                          texture=grey),
                      "max_depth": 2},
            "target": dict(PLANE_VIEWS),
            # Shading constrains slopes, not heights: a coarse level invents low-frequency relief (measured:
            # error 0.2 -> 0.5 at 8-64² on the full map). Measured in 60 s (heights through a sigmoid then):
            # 256² alone 0.081, 128-256 0.090.
            "fit": {"params": ["height"], "metric_resolution": 64, "start_resolution": 256,
                    "max_resolution": 256}},
    }


def case_height_course():
    """Where it fails: the full 1839-wide map, the course's one side light, the bricks' albedo."""
    path = asset("tp", "bumpmap.png")
    if path is None:
        return None
    return {
        "title": "bumpmap.png (full, 1839 wide) as height, one side light", "seconds": 60.0,
        "config": {
            "scene": {"scene_dict": lambda: scenes.preset("bump", height=str(path)), "max_depth": 2},
            "target": dict(PLANE_VIEWS),
            "fit": {"params": ["height"], "metric_resolution": 64, "start_resolution": 128,
                    "max_resolution": 256}},
    }


CASES = {"waterbottle": case_waterbottle, "metalness": case_metalness, "height": case_height,
         "height_course": case_height_course}


def _at(history, name, t):
    """The map error of ``name`` at time ``t`` (the last record at or before it)."""
    best = history[0]["map_error"].get(name)
    for h in history:
        if h["t"] <= t + 1e-9 and name in h.get("map_error", {}):
            best = h["map_error"][name]
    return best


def _thin(history, points: int = 300):
    """At most ``points`` records, evenly spread, first and last kept: the chart needs no more, the JSON stays small."""
    if len(history) <= points:
        return history
    keep = np.unique(np.linspace(0, len(history) - 1, points).round().astype(int))
    return [history[i] for i in keep]


def run_case(name, case, quick: bool):
    seconds = case["seconds"] * (0.25 if quick else 1.0)
    table = {k: dict(v) for k, v in case["config"].items()}
    table["fit"].update({"seconds": seconds, "iterations": 100_000, "progress": False})
    print(f"\n== {name}: {case['title']}, {seconds:.0f} s per method")
    t = time.perf_counter()
    ours = fit(config_from_dict(table))
    if ours.status != "completed":
        print(f"pbrfit: {ours.status}: {ours.message}")
    print(f"pbrfit: {ours.report['iterations']} steps in {ours.report['seconds']:.1f} s "
          f"(setup + targets + compile {time.perf_counter() - t - ours.report['seconds']:.1f} s)")
    t = time.perf_counter()
    base = baseline_fit(config_from_dict(table), seconds)
    print(f"baseline: {base['steps']} steps in {base['seconds']:.1f} s")
    # Map errors are in the history every few steps only (fitting.optimize.METRICS_EVERY).
    ours_hist = [{"t": 0.0, "map_error": {n: p.get("rmse_initial") for n, p in ours.report["params"].items()}}] \
        + [h for h in ours.report["history"] if "map_error" in h]
    record = {"title": case["title"], "seconds": seconds, "params": {}}
    for pname, p in ours.report["params"].items():
        if "rmse_seen" not in p:
            continue
        t_end = min(seconds, ours.report["seconds"], base["seconds"])
        e_ours = _at(ours_hist, pname, t_end)
        e_base = _at(base["history"], pname, t_end)
        record["params"][pname] = {
            "rmse_initial": p.get("rmse_initial"), "pbrfit_rmse": e_ours, "baseline_rmse": e_base,
            "ratio": (e_base / e_ours) if e_ours else None, "at_seconds": t_end,
            "seen_fraction": p["seen_fraction"], "metric_resolution": p.get("metric_resolution"),
            "pbrfit_rmse_resolved": p.get("rmse_resolved"), "resolved_fraction": p.get("resolved_fraction"),
            "baseline_rmse_resolved": base.get("rmse_resolved", {}).get(pname),
            "pbrfit_ladder": p.get("ladder"), "offset_invariant": p.get("offset_invariant"),
            "target_rmse_met": e_ours is not None and e_ours <= TARGET_RMSE,
            "target_ratio_met": bool(e_ours and e_base / e_ours >= TARGET_RATIO)}
        print(f"  {pname}: start {p.get('rmse_initial'):.3f}; at {t_end:.0f} s pbrfit {e_ours:.3f}, "
              f"baseline {e_base:.3f} ({e_base / e_ours:.1f}x); seen {100 * p['seen_fraction']:.0f}% of texels")
        if p.get("rmse_resolved") is not None:
            print(f"    over the {100 * p['resolved_fraction']:.0f}% resolved (>= 1 pixel per texel): pbrfit "
                  f"{p['rmse_resolved']:.3f}, baseline {base['rmse_resolved'].get(pname, float('nan')):.3f} (final)")
    record["pbrfit"] = {"steps": ours.report["iterations"], "seconds": ours.report["seconds"],
                        "held_out_psnr": ours.report["held_out_psnr"],
                        "history": [(h["t"], h["map_error"]) for h in _thin(ours_hist)]}
    record["_panels"] = map_panels(ours, base)
    record["baseline"] = {"steps": base["steps"], "seconds": base["seconds"],
                          "history": [(h["t"], h["map_error"]) for h in _thin(base["history"])]}
    return record


def _as_metric(value, fp):
    """A map as the metric sees it (``FittedParam.on_metric_grid``: within islands on an atlas), one channel."""
    return fp.on_metric_grid(value)[..., 0]


def map_panels(ours, base) -> list:
    """Per fitted map with a known truth: truth, pbrfit, baseline, |pbrfit error| and coverage, at the metric."""
    panels = []
    for fp in ours.params:
        if fp.kind != "map" or fp.truth is None:
            continue
        truth = np.asarray(fp.truth_metric, np.float64)[..., 0]
        fitted = _as_metric(ours.maps[fp.name], fp)
        baseline = _as_metric(base["maps"][fp.name], fp)
        seen = fp.metric_coverage > 0
        if fp.offset_invariant:  # heights: mean removed over the seen texels, divided by the truth's range
            span = float(np.ptp(truth[seen])) or 1.0
            truth, fitted, baseline = ((m - m[seen].mean()) / span + 0.5 for m in (truth, fitted, baseline))
        panels.append({"name": fp.name, "truth": truth, "pbrfit": fitted, "baseline": baseline, "seen": seen,
                       "resolved": fp.resolved, "coverage": fp.metric_coverage})
    return panels


def map_figure(records, path):
    """Which texels: truth | pbrfit | baseline | pbrfit's error | coverage, one row per fitted map (blue:
    texels no fitted view sees)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(name, panel) for name, rec in records.items() for panel in rec.get("_panels", [])]
    if not rows:
        return
    grey, hot = plt.get_cmap("gray").copy(), plt.get_cmap("magma").copy()
    for cmap in (grey, hot):
        cmap.set_bad("#5b7db1")  # texels no view sees
    fig, axes = plt.subplots(len(rows), 5, figsize=(12, 2.6 * len(rows)), squeeze=False)
    for (title, panel), ax_row in zip(rows, axes):
        unseen = ~panel["seen"]
        for ax, key in zip(ax_row[:3], ("truth", "pbrfit", "baseline")):
            shown = np.ma.masked_array(panel[key], unseen)
            ax.imshow(shown, cmap=grey, vmin=0, vmax=1, interpolation="nearest")
            ax.set_title(f"{panel['name']}: {key}", fontsize=8)
        ax_row[0].set_ylabel(title, fontsize=9)
        error = np.ma.masked_array(np.abs(panel["pbrfit"] - panel["truth"]), unseen)
        im = ax_row[3].imshow(error, cmap=hot, vmin=0, vmax=0.5, interpolation="nearest")
        ax_row[3].contour(panel["resolved"] | unseen, levels=[0.5], colors="cyan", linewidths=0.5)
        ax_row[3].set_title("|pbrfit - truth|; cyan: resolved edge", fontsize=8)
        fig.colorbar(im, ax=ax_row[3], fraction=0.046)
        ax_row[4].imshow(np.log1p(panel["coverage"]), cmap="viridis", interpolation="nearest")
        ax_row[4].set_title("pixel hits per texel (log)", fontsize=8)
        for ax in ax_row:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def chart(records, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(records), figsize=(5 * len(records), 3.8), squeeze=False)
    for ax, (name, rec) in zip(axes[0], records.items()):
        for i, pname in enumerate(rec["params"]):
            colour = f"C{i}"
            for method, style in (("pbrfit", "-"), ("baseline", "--")):
                pts = [(t, e[pname]) for t, e in rec[method]["history"] if e.get(pname) is not None]
                ax.plot([p[0] for p in pts], [p[1] for p in pts], style, color=colour, lw=1.4,
                        label=f"{pname}, {method}")
        ax.axhline(TARGET_RMSE, color="grey", lw=0.8, ls=":", label="target 0.05")
        ax.set_title(rec["title"], fontsize=9)
        ax.set_xlabel("seconds (2-core CPU, llvm_ad_rgb)")
        ax.set_ylabel("map RMSE over seen texels")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="a quarter of each time budget (a smoke run)")
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    out = Path(args.out)
    records, skipped = {}, []
    for name in args.cases.split(","):
        case = CASES[name]()
        if case is None:
            skipped.append(name)
            print(f"== {name}: skipped (shared asset missing)")
            continue
        records[name] = run_case(name, case, args.quick)
    machine = f"{os.cpu_count()}-core CPU ({platform.processor() or platform.machine()}), {mi.variant()}"
    data = {"benchmark": "fit_vs_baseline", "machine": machine, "quick": args.quick,
            "mitsuba": mi.__version__, "targets": {"rmse": TARGET_RMSE, "ratio": TARGET_RATIO},
            "skipped": skipped, "cases": records}
    out.mkdir(parents=True, exist_ok=True)
    if records:
        chart(records, out / "fit_vs_baseline.png")
        map_figure(records, out / "fit_vs_baseline_maps.png")
    for rec in records.values():
        rec.pop("_panels", None)
    (out / "fit_vs_baseline.json").write_text(json.dumps(data, indent=1, default=float))
    print(f"\nmachine: {machine}; wrote {out / 'fit_vs_baseline.json'}, fit_vs_baseline.png and "
          "fit_vs_baseline_maps.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
