"""What the metric grid should hold on a UV atlas: the truth brought down within its islands, or the plain box.

A map on an atlas is scored on a coarse grid (its ladder's last level). A plain box average there mixes texels
of far-apart parts of the surface and the gutters' fill; ``fitting.metrics.IslandGrid`` averages, per grid
texel, only the texels of its own island. This benchmark asks the renders which of the two is the surface the
views show: for each fitted map of a corpus case, it renders every view (fitted and held-out, at common random
numbers, the other maps at their truths) with the map set to

- the truth itself, at the texture's resolution;
- the truth brought down to the metric grid within islands (``IslandGrid.mean``);
- the truth's plain box average on that grid (``fitting.resample.resize``);
- the fit's start (the middle of the range);
- with ``--fits DIR``, the map a corpus fit of the case left there (``DIR/<case>/maps/<param>.exr``),

and prints each one's loss (mean squared error per pixel) beside its error under both metrics. No fit is run:
the case's targets are rendered from its config.

    python benchmarks/atlas_metric.py [--cases atlas] [--spp 32] [--fits DIR] [--results docs/results]

Writes ``atlas_metric.json`` to ``--results``.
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
import numpy as np  # noqa: E402

import corpus  # noqa: E402
import corpus_cases  # noqa: E402
from fitting.metrics import grid_rmse  # noqa: E402
from fitting.resample import resize  # noqa: E402


def problem_of(name: str):
    """(case, its problem with targets rendered from its config), or (None, None) when its asset is absent."""
    from fitting import config_from_dict
    from fitting.problem import Problem

    case = corpus_cases.cases()[name]()
    if case is None:
        return None, None
    return case, Problem.build(config_from_dict(corpus.case_table(case, 120.0)))


def measure(problem, spp: int, folder: Path | None = None) -> dict:
    """{map name: {candidate: {"loss", "error_within_islands", "error_plain_box"}}} (see the module docstring);
    ``folder``: a fit of the case, whose maps join the candidates."""
    from fitting.outputs import file_name
    from fitting.select import HeldOutJudge
    from scenes.images import read_image

    judge = HeldOutJudge(problem, spp)
    truths = {fp.key: np.asarray(fp.truth, np.float64).reshape(*np.shape(fp.truth)[:2], -1) for fp in problem.fitted}
    out = {}
    for fp in problem.fitted:
        if fp.kind != "map" or fp.metric_islands is None or fp.truth is None:
            continue
        truth, grid = truths[fp.key], fp.metric_islands
        plain_truth = resize(truth, fp.metric_shape)
        seen = fp.metric_coverage > 0
        middle = 0.5 * (fp.mapping.lo + fp.mapping.hi)
        candidates = {"truth": truth, "within islands": grid.mean(truth), "plain box": plain_truth,
                      "start": np.full((*fp.metric_shape, truth.shape[-1]), middle)}
        fitted = None if folder is None else folder / "maps" / f"{file_name(fp.name)}.exr"
        if fitted is not None and fitted.is_file():
            candidates["the fit"] = read_image(fitted).astype(np.float64)[..., : truth.shape[-1]]
        rows = {}
        for label, value in candidates.items():
            answers = dict(truths, **{fp.key: value})
            loss = judge.loss(judge.residuals(answers), 0)
            rows[label] = {"loss": loss,
                           "error_within_islands": grid_rmse(fp.on_metric_grid(value), fp.truth_metric, seen)["rmse"],
                           "error_plain_box": grid_rmse(resize(value, fp.metric_shape), plain_truth, seen)["rmse"]}
            print(f"  {fp.name:10s} {label:15s} loss {loss:.4g} ({loss / rows['truth']['loss'] - 1:+.1%} of the "
                  f"truth's)  error within islands {rows[label]['error_within_islands']:.3f}  "
                  f"plain box {rows[label]['error_plain_box']:.3f}", flush=True)
        out[fp.name] = {"metric_grid": list(fp.metric_shape), "texture": list(fp.full_shape[:2]),
                        "islands": int(fp.metric_islands.labels.max()) + 1, "candidates": rows}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", default="atlas", help="comma-separated corpus cases (default: atlas)")
    parser.add_argument("--spp", type=int, default=32, help="samples per pixel of every render (default 32)")
    parser.add_argument("--fits", help="a folder of corpus fits (benchmarks/corpus.py --out): their maps join in")
    parser.add_argument("--results", default=str(corpus.RESULTS))
    args = parser.parse_args(argv)
    known = corpus_cases.cases()
    names = [n.strip() for n in args.cases.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"pbrfit: error: --cases: no case {unknown[0]!r}; the cases are: {', '.join(known)}")
    record = {"benchmark": "atlas_metric", "command": " ".join(["python", "benchmarks/atlas_metric.py",
                                                                  *(argv if argv is not None else sys.argv[1:])]),
              "machine": f"{platform.machine()}, {os.cpu_count()} cores", "spp": args.spp, "cases": {}}
    for name in names:
        t0 = time.perf_counter()
        case, problem = problem_of(name)
        if problem is None:
            print(f"{name}: skipped, its asset is absent here")
            continue
        print(f"{name}: {case['title']}", flush=True)
        folder = Path(args.fits) / name if args.fits else None
        record["cases"][name] = measure(problem, args.spp, folder if folder and folder.is_dir() else None)
        print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    (results / "atlas_metric.json").write_text(json.dumps(record, indent=1))
    print(f"wrote {results / 'atlas_metric.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
