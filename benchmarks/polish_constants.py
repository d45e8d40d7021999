"""Two fitted constants that trade, analysed with and without the Gauss-Newton polish (fitting/polish.py).

A gold sphere (``tests/fitting/fit_fixtures.sphere_scene(0.3)``: metallic 1, roughness 0.3) with both fitted, 24² x
4 views, 4 samples a step, fitted for each step count and seed; each fit is then analysed twice on its own
checkpoint (``fitting.open_fit``), ``fitting.optimize.POLISH`` off and on, at the same analysis seeds. It prints each
fit's answers, sigmas and distances in sigmas, the RMSE and the share within two sigma per parameter, and writes a
JSON record.

    python benchmarks/polish_constants.py --steps 60,150,400 --seeds 1,2,4,5 --out /tmp/polish --results DIR

A folder of ``--out`` that already holds a finished fit of the same config is analysed again, not refitted.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "fitting"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

import numpy as np  # noqa: E402

TRUTH = {"metallic": 1.0, "roughness": 0.3}


def config(steps: int, seed: int):
    from fit_fixtures import make_config, sphere_scene

    return make_config(sphere_scene(TRUTH["roughness"]), list(TRUTH), res=24, views=4, iterations=steps, spp=4,
                       seed=seed)


def analysed(folder: Path, steps: int, seed: int) -> dict:
    """{"off"|"on": {name: figures}}: the fit in ``folder`` (fitted first if it holds none) analysed both ways."""
    from fitting import FitError, fit, open_fit, optimize

    try:
        open_fit(config(steps, seed), folder)
    except FitError:
        fit(config(steps, seed), folder, overwrite=True)
    out = {}
    for polish in (False, True):
        optimize.POLISH = polish
        run = open_fit(config(steps, seed), folder)
        run.analyse()
        figures = {"analysis_seconds": run.analysis_seconds}
        for fp in run.problem.fitted:
            value = float(np.ravel(run.final[fp.key])[0])
            sigma = float(np.max(run.sigma[fp.key]))
            figures[fp.name] = {"value": value, "sigma": sigma, "z": abs(value - TRUTH[fp.name]) / max(sigma, 1e-12),
                                "polish": run.polish.get(fp.name)}
        out["on" if polish else "off"] = figures
    return out


def summary(fits: list) -> dict:
    found = {}
    for way in ("off", "on"):
        for name, truth in TRUTH.items():
            rows = [f[way][name] for f in fits]
            errors = np.array([r["value"] - truth for r in rows])
            found[f"{name} {way}"] = {"rmse": float(np.sqrt(np.mean(errors ** 2))),
                                      "within_two_sigma": int(sum(r["z"] <= 2 for r in rows)), "fits": len(rows),
                                      "sigma_median": float(np.median([r["sigma"] for r in rows]))}
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", default="60,150,400")
    parser.add_argument("--seeds", default="1,2,4,5")
    parser.add_argument("--out", type=Path, default=Path("polish_fits"))
    parser.add_argument("--results", type=Path, default=Path("."))
    args = parser.parse_args(argv)
    fits = []
    t0 = time.perf_counter()
    for steps in (int(s) for s in args.steps.split(",")):
        for seed in (int(s) for s in args.seeds.split(",")):
            found = analysed(args.out / f"gold_{steps}_{seed}", steps, seed)
            fits.append({"steps": steps, "seed": seed, **found})
            cells = "  ".join(f"{way}: " + ", ".join(f"{n} {found[way][n]['value']:.4f} +- {found[way][n]['sigma']:.4f}"
                                                      f" ({found[way][n]['z']:.1f} sigma)" for n in TRUTH)
                              for way in ("off", "on"))
            print(f"{steps:4d} steps, seed {seed}:  {cells}", flush=True)
    table = summary(fits)
    print()
    for row, figures in table.items():
        print(f"{row:14s} RMSE {figures['rmse']:.4f}  within 2 sigma {figures['within_two_sigma']} of {figures['fits']}"
              f"  median sigma {figures['sigma_median']:.4f}")
    import mitsuba as mi

    record = {"benchmark": "polish_constants", "command": " ".join(sys.argv),
              "machine": f"{platform.machine()}, {__import__('os').cpu_count()}-core CPU, {mi.variant()}",
              "seconds": time.perf_counter() - t0, "truth": TRUTH, "summary": table, "fits": fits}
    args.results.mkdir(parents=True, exist_ok=True)
    path = args.results / "polish_constants.json"
    path.write_text(json.dumps(record, indent=2))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
