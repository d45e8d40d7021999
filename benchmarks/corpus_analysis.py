"""Which texels miss in the corpus, and why: each fitted map's error and its calibration's misses, split by the
texels' kind, from the folders that ``benchmarks/corpus.py --out DIR`` wrote.

For every case whose fit folder exists, the case's problem is built again from its config and the targets the
fit saved (no render: the truths, the coverage and the metric grid come from the scene, as in the fit), and
each fitted map (``maps/<param>.exr``) with its sigma (``uncertainty/<param>.exr``) is compared with the truth on
the metric grid, as the report measures them (``fitting.metrics.error_by_group``). Groups of seen texels:

- ``resolved`` / ``seen_unresolved`` (``metrics.resolved_mask``), ``identifiable`` / ``unidentifiable`` (sigma at
  most 5 % of the range or not), and ``hits_low`` / ``hits_mid`` / ``hits_high``: the thirds of the seen texels
  by their pixel hits (a sphere's poles and rim, a surface seen edge-on, fall in the first);
- where the material has a base-colour texture (its truth): ``colour_edge`` / ``colour_interior``, texels that
  straddle two of its 16 Oklab clusters (``fitting.regions``) or lie inside one, the borders a region model draws;
- metallic and metalness: ``metal`` / ``dielectric`` / ``between`` by the truth (at least 0.99, at most 0.01);
- ``atlas``: ``island_edge`` (within one metric texel of a gutter or another island), ``island_interior``, and
  ``gutter`` (seen texels whose centre lies in a gutter: the views' bilinear footprint reaches them);
- beside a fitted metallic with a truth: ``metallic_right`` / ``metallic_wrong``, where that map is within 0.25
  of its truth or not (the flips' second basin);
- ``truth_border`` / ``truth_flat``: texels whose truth, at the texture's own resolution, spans more than
  ``BORDER_SPAN`` of the range within the texel or not (a border the metric grid's texel holds), and
  ``identifiable_border``: those of the first the sigma calls identifiable (the map's grid claimed certain);
- ``fine_detail`` also scores the answer against the truth's mean (what the views can see), ``uniform_sky`` how
  far the answer moved from the start.

Each group gives its share of the seen texels, its RMSE, its mean error (a bias), ``z_rms`` (the errors over their
sigma: 1 where the sigma is right), its share of the squared error, its calibration and its share of the
calibration's misses. Prints one line per group; writes ``--results``/``--name``.

    python benchmarks/corpus_analysis.py --out DIR/out [--cases atlas,smooth] [--results docs/results] \\
        [--name corpus_analysis.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)
import numpy as np  # noqa: E402

import corpus  # noqa: E402
import corpus_cases  # noqa: E402
from fitting.metrics import error_by_group, resolved_mask  # noqa: E402
from fitting.resample import resize  # noqa: E402
from fitting.uncertainty import IDENTIFIABLE_SIGMA  # noqa: E402
from scenes.images import read_image  # noqa: E402

#: Base-colour clusters whose borders make the ``colour_edge`` group (the finer of ``regions.COLOUR_COUNTS``).
COLOUR_CLUSTERS = 16
#: The order groups are printed in.
ORDER = ("seen", "resolved", "seen_unresolved", "identifiable", "unidentifiable", "hits_low", "hits_mid",
         "hits_high", "colour_edge", "colour_interior", "metal", "dielectric", "between", "island_edge",
         "island_interior", "gutter", "metallic_right", "metallic_wrong", "truth_border", "truth_flat",
         "identifiable_border")
#: A texel whose truth at the texture's resolution spans more than this share of the range holds a border.
BORDER_SPAN = 0.1
#: A texel's fitted metallic counts as *wrong* (the other basin: a metal for a dielectric) this far from its truth.
METALLIC_WRONG = 0.25


def near_island_edge(islands: np.ndarray) -> np.ndarray:
    """Island texels with a 4-neighbour in a gutter or on another island."""
    padded = np.pad(islands, 1, mode="edge")
    centre = padded[1:-1, 1:-1]
    edge = np.zeros(islands.shape, bool)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        edge |= padded[1 + dy:1 + dy + islands.shape[0], 1 + dx:1 + dx + islands.shape[1]] != centre
    return edge & (islands >= 0)


def truth_span(fp) -> np.ndarray:
    """(h, w) on the metric grid: how far the truth's texels of the texture's own resolution within each metric
    texel lie apart (largest channel's max - min)."""
    from fitting.islands import parent_texels

    truth = np.asarray(fp.truth, np.float64)
    truth = truth.reshape(*truth.shape[:2], -1)
    grid = tuple(fp.metric_shape)
    parent = parent_texels(truth.shape[:2], grid)
    n = grid[0] * grid[1]
    span = np.zeros(n)
    for c in range(truth.shape[-1]):
        values = truth[..., c].ravel()
        high, low = np.full(n, -np.inf), np.full(n, np.inf)
        np.maximum.at(high, parent, values)
        np.minimum.at(low, parent, values)
        span = np.maximum(span, np.where(np.isfinite(high - low), high - low, 0.0))
    return span.reshape(grid)


def problem_of(name: str, folder: Path):
    """(case, the case's problem with the targets its fit saved), or (None, None) when its asset is absent."""
    from fitting import config_from_dict
    from fitting.problem import Problem

    case = corpus_cases.cases()[name]()
    if case is None:
        return None, None
    config = config_from_dict(corpus.case_table(case, 120.0))  # any budget: it does not change the problem
    names = [f"view_{i:03d}.exr" for i in range(config.target.views)] + \
            [f"held_{i:03d}.exr" for i in range(config.target.held_out)]
    missing = [n for n in names if not (folder / "targets" / n).is_file()]
    if missing:
        raise SystemExit(f"pbrfit: error: {folder / 'targets' / missing[0]}: missing; the fit's saved targets are "
                         "needed to rebuild its problem")
    targets = [read_image(folder / "targets" / f"view_{i:03d}.exr", "linear") for i in range(config.target.views)]
    held = [read_image(folder / "targets" / f"held_{i:03d}.exr", "linear") for i in range(config.target.held_out)]
    return case, Problem.build(config, cached_targets=(targets, held))


def texel_groups(name: str, case: dict, problem, fp, sigma: np.ndarray) -> dict:
    """{group: (h, w) bool on the metric grid} for this case and parameter (see the module docstring)."""
    from fitting.regions import base_colour_texture, colour_partition, label_grid, shares_of

    coverage = np.asarray(fp.metric_coverage, np.float64)
    seen = coverage > 0
    resolved = resolved_mask(coverage)
    identifiable = sigma <= IDENTIFIABLE_SIGMA * (fp.mapping.hi - fp.mapping.lo)
    out = {"seen": seen, "resolved": resolved, "seen_unresolved": seen & ~resolved,
           "identifiable": identifiable, "unidentifiable": ~identifiable}
    low, high = np.quantile(coverage[seen], [1 / 3, 2 / 3])
    out.update(hits_low=seen & (coverage <= low), hits_mid=seen & (coverage > low) & (coverage <= high),
               hits_high=seen & (coverage > high))
    base = base_colour_texture(problem, fp, {})  # the scene's own texture: the truth, before the fit's start
    if base is not None:
        grid = label_grid(fp.full_shape)
        partition = colour_partition(resize(base, grid) if base.shape[:2] != grid else base, COLOUR_CLUSTERS)
        if partition is not None:
            shares = shares_of(partition.labels, partition.count, fp.metric_shape).max(axis=1)
            inside = shares.reshape(fp.metric_shape) >= 0.999
            out.update(colour_edge=~inside, colour_interior=inside)
    if fp.truth is not None and np.ndim(fp.truth) >= 2:
        border = truth_span(fp) > BORDER_SPAN * (fp.mapping.hi - fp.mapping.lo)
        out.update(truth_border=border, truth_flat=~border, identifiable_border=border & identifiable)
    if fp.name in ("metallic", "metalness"):
        truth = fp.truth_metric.max(axis=-1)
        out.update(metal=truth >= 0.99, dielectric=truth <= 0.01, between=(truth > 0.01) & (truth < 0.99))
    if name == "atlas":
        islands = case["truth"]["atlas"].island_map(fp.metric_shape[0])
        edge = near_island_edge(islands)
        out.update(island_edge=edge, island_interior=(islands >= 0) & ~edge, gutter=islands < 0)
    return out


def metallic_basin(problem, fp, folder: Path) -> dict:
    """``metallic_right`` / ``metallic_wrong`` on ``fp``'s metric grid: where the fitted metallic of the same
    material is within ``METALLIC_WRONG`` of its truth or not (a map's misses in the flips' second basin or
    outside it); empty for the metallic map itself, or where no metallic with a truth was fitted beside it."""
    from fitting.outputs import file_name
    from fitting.params import material_of

    metallic = next((other for other in problem.fitted if other.name == "metallic" and other is not fp
                     and material_of(other.key) == material_of(fp.key)), None)
    path = None if metallic is None else folder / "maps" / f"{file_name(metallic.name)}.exr"
    if metallic is None or metallic.truth is None or fp.metric_shape is None or not path.exists():
        return {}
    grid = tuple(fp.metric_shape)
    fitted = resize(read_image(path).astype(np.float64)[..., :1], grid)[..., 0]
    truth = resize(np.asarray(metallic.truth, np.float64).reshape(*np.shape(metallic.truth)[:2], -1)[..., :1],
                   grid)[..., 0]
    wrong = np.abs(fitted - truth) > METALLIC_WRONG
    return {"metallic_right": ~wrong, "metallic_wrong": wrong}


def analyse_param(name: str, case: dict, problem, fp, folder: Path) -> dict | None:
    """The split of one fitted map (see the module docstring), or None without a truth or the fit's files."""
    from fitting.outputs import file_name

    base = file_name(fp.name)
    map_file, sigma_file = folder / "maps" / f"{base}.exr", folder / "uncertainty" / f"{base}.exr"
    if fp.truth_metric is None or fp.metric_shape is None or not map_file.exists() or not sigma_file.exists():
        return None
    # On the metric grid as the report reads it (``Problem.map_errors``, ``FittedParam.on_metric_grid``).
    fitted = fp.on_metric_grid(read_image(map_file).astype(np.float64)[..., : fp.channels])
    sigma = read_image(sigma_file).astype(np.float64)[..., : fp.channels]
    sigma = np.sqrt(np.maximum(resize(sigma * sigma, tuple(fp.metric_shape)), 0.0)).max(axis=-1)
    truth = np.asarray(fp.truth_metric, np.float64)
    seen = np.asarray(fp.metric_coverage) > 0
    groups = texel_groups(name, case, problem, fp, sigma)
    groups.update(metallic_basin(problem, fp, folder))
    result = error_by_group(fitted, truth, sigma, seen, groups, fp.offset_invariant)
    if fp.offset_invariant:  # a height: in units of the truth's seen relief, as the report gives it
        span = float(np.ptp(truth[seen])) or 1.0
        for entry in result.values():
            if "rmse" in entry:
                entry["rmse"] /= span
    if name == "fine_detail":  # what the views can see: the stripes' mean
        mean = np.full_like(truth, float(np.mean(case["truth"]["roughness"])))
        result["against_truth_mean"] = error_by_group(fitted, mean, sigma, seen, {"seen": seen})["seen"]
    if name == "uniform_sky":
        result["moved_from_start"] = float(np.sqrt(np.mean((fitted[seen] - 0.5) ** 2)))
    report = json.loads((folder / "report.json").read_text())["params"].get(fp.name, {})
    result["report"] = {key: report.get(key) for key in ("rmse_seen", "calibration", "model", "identifiable_fraction")}
    return result


def line(case_param: str, result: dict) -> str:
    parts = []
    for group in ORDER + ("against_truth_mean",):
        value = result.get(group)
        if not value or not value.get("texels"):
            continue
        share = f" {100 * value['share_of_seen']:.0f}% of seen," if group not in ("seen", "against_truth_mean") else ""
        parts.append(f"{group}:{share} rmse {value['rmse']:.3f} ({100 * value['share_of_squared_error']:.0f}% of "
                     f"sq. err.), bias {value['mean_error']:+.3f}, z {value['z_rms']:.1f}, calib "
                     f"{100 * value['calibration']:.0f}% ({100 * value['share_of_misses']:.0f}% of misses)")
    if "moved_from_start" in result:
        parts.append(f"moved from start {result['moved_from_start']:.3f}")
    return f"{case_param}:\n    " + "\n    ".join(parts)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(corpus.OUT), help="the fits' folders (one per case)")
    parser.add_argument("--cases", help="comma-separated case names (default: every case with a folder)")
    parser.add_argument("--results", default=str(corpus.RESULTS))
    parser.add_argument("--name", default="corpus_analysis.json", help="the record's file name in --results")
    args = parser.parse_args(argv)
    known = corpus_cases.cases()
    names = [n.strip() for n in args.cases.split(",")] if args.cases else list(known)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"pbrfit: error: --cases: no case {unknown[0]!r}; the cases are: {', '.join(known)}")
    results = Path(args.results)
    record = results / args.name
    earlier = json.loads(record.read_text()) if record.exists() and args.cases else {}
    analysis = earlier.get("maps", {})
    commands = earlier.get("commands", []) + [" ".join(["python", "benchmarks/corpus_analysis.py", *(argv or sys.argv[1:])])]
    for name in names:
        folder = Path(args.out) / name
        if not (folder / "report.json").is_file():
            continue
        case, problem = problem_of(name, folder)
        if problem is None:
            print(f"{name}: skipped, its asset is absent here")
            continue
        for fp in problem.fitted:
            result = analyse_param(name, case, problem, fp, folder)
            if result is not None:
                analysis[f"{name}: {fp.name}"] = result
                print(line(f"{name}: {fp.name}", result), flush=True)
    results.mkdir(parents=True, exist_ok=True)
    # A record updated by several runs (one per folder of fits) keeps each run's command.
    record.write_text(json.dumps({"benchmark": "corpus_analysis", "commands": commands,
                                  "machine": f"{platform.machine()}, {os.cpu_count()} cores", "maps": analysis},
                                 indent=1))
    print(f"wrote {record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
