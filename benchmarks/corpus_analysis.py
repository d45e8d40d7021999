"""Which texels miss in the corpus, and why: the error of each procedural case's fitted maps split by the
texels' kind, from the folders that ``benchmarks/corpus.py`` wrote.

For every procedural case whose fit folder exists (``--out``, default ``benchmarks/out/corpus``), each
fitted map (``maps/<param>.exr``) is compared with the case's truth at the metric grid (the finest fitted
level, where ``coverage/<param>.exr`` counts the pixel hits) by ``fitting.metrics.map_rmse``, over:

- the seen texels, the resolved ones (``metrics.resolved_mask``) and the seen but unresolved ones;
- ``atlas``: texels next to an island's edge (within one metric texel of a gutter or another island),
  island interiors, and seen texels whose centre lies in a gutter (the views' bilinear footprint reaches
  them; their truth blends the island with the gutter's fill);
- ``dark`` and ``piecewise``: each value of the truth (metal against dielectric regions);
- ``fine_detail``: the answer against the truth's mean (what the views can see) as well as the truth;
- ``uniform_sky``: how far the answer moved from the start (0.5).

Prints one line per group and writes ``docs/results/corpus_analysis.json``.

    python benchmarks/corpus_analysis.py [--out benchmarks/out/corpus] [--results docs/results]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)
import numpy as np  # noqa: E402

import corpus  # noqa: E402
import corpus_cases  # noqa: E402
from fitting.metrics import map_rmse, resolved_mask  # noqa: E402
from fitting.resample import resize  # noqa: E402
from scenes.images import read_image  # noqa: E402


def _rmse(fitted, truth, coverage, mask) -> dict:
    """As the fit's report measures it: the truth box-filtered to the metric grid first (``Problem``'s
    ``truth_metric``), then ``map_rmse`` over ``mask``."""
    mask = mask & (coverage > 0)
    if not mask.any():
        return {"rmse": None, "texels": 0}
    truth = resize(np.asarray(truth, np.float64)[..., None], coverage.shape)
    r = map_rmse(fitted, truth, coverage, coverage.shape, mask=mask)
    return {"rmse": r["rmse"], "texels": r["texels"], "share_of_seen": float(mask.sum() / (coverage > 0).sum())}


def near_island_edge(islands: np.ndarray) -> np.ndarray:
    """Island texels with a 4-neighbour in a gutter or on another island."""
    padded = np.pad(islands, 1, mode="edge")
    centre = padded[1:-1, 1:-1]
    edge = np.zeros(islands.shape, bool)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        edge |= padded[1 + dy:1 + dy + islands.shape[0], 1 + dx:1 + dx + islands.shape[1]] != centre
    return edge & (islands >= 0)


def groups(name: str, case: dict, pname: str, truth: np.ndarray, shape) -> dict:
    """{group: (h, w) bool mask at the metric grid} beyond seen / resolved, for this case."""
    out = {}
    if name == "atlas":
        islands = case["truth"]["atlas"].island_map(shape[0])
        edge = near_island_edge(islands)
        out.update(island_edge=edge, island_interior=(islands >= 0) & ~edge, gutter=islands < 0)
    if name in ("dark", "piecewise") and pname == "metallic":
        metric_truth = resize(truth[..., None], shape)[..., 0]
        out.update(metal=metric_truth > 0.99, dielectric=metric_truth < 0.01)
    return out


def analyse_param(name, case, pname, folder: Path) -> dict | None:
    truth = case["truth"].get(pname)
    map_file, cover_file = folder / "maps" / f"{pname}.exr", folder / "coverage" / f"{pname}.exr"
    if truth is None or not map_file.exists() or not cover_file.exists():
        return None
    truth = np.asarray(truth, np.float64)
    truth = truth[..., 0] if truth.ndim == 3 else truth
    fitted = read_image(map_file)[..., 0].astype(np.float64)
    coverage = read_image(cover_file)[..., 0].astype(np.float64)
    seen = coverage > 0
    resolved = resolved_mask(coverage)
    result = {"seen": _rmse(fitted, truth, coverage, seen), "resolved": _rmse(fitted, truth, coverage, resolved),
              "seen_unresolved": _rmse(fitted, truth, coverage, seen & ~resolved)}
    for group, mask in groups(name, case, pname, truth, coverage.shape).items():
        result[group] = _rmse(fitted, truth, coverage, mask)
    metric_truth = resize(truth[..., None], coverage.shape)[..., 0]
    metric_fit = resize(fitted[..., None], coverage.shape)[..., 0]
    result["mean_bias_seen"] = float((metric_fit - metric_truth)[seen].mean())
    if name == "fine_detail":  # what the views can see: the stripes' mean
        mean = np.full_like(truth, truth.mean())
        result["against_truth_mean"] = _rmse(fitted, mean, coverage, seen)
    if name == "uniform_sky":
        result["moved_from_start"] = float(np.sqrt(np.mean((metric_fit[seen] - 0.5) ** 2)))
        result["start_rmse"] = _rmse(np.full_like(truth, 0.5), truth, coverage, seen)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(corpus.OUT))
    parser.add_argument("--results", default=str(corpus.RESULTS))
    args = parser.parse_args(argv)
    analysis = {}
    for name, build in corpus_cases.PROCEDURAL.items():
        folder = Path(args.out) / name
        if not folder.is_dir():
            continue
        case = build()
        for pname in case["config"]["fit"]["params"]:
            result = analyse_param(name, case, pname, folder)
            if result is None:
                continue
            analysis[f"{name}: {pname}"] = result
            parts = []
            for group, value in result.items():
                if isinstance(value, dict) and value.get("rmse") is not None:
                    share = f" ({100 * value['share_of_seen']:.0f}%)" if "share_of_seen" in value else ""
                    parts.append(f"{group} {value['rmse']:.3f}{share}")
                elif isinstance(value, float):
                    parts.append(f"{group} {value:+.3f}")
            print(f"{name}: {pname}: " + "; ".join(parts))
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    (results / "corpus_analysis.json").write_text(json.dumps(analysis, indent=1))
    print(f"wrote {results / 'corpus_analysis.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
