"""Two fitted constants that trade, analysed with and without the Gauss-Newton polish (fitting/polish.py).

A gold sphere (``tests/fitting/fit_fixtures.sphere_scene(0.3)``: metallic 1, roughness 0.3) with both fitted, 24² x
4 views, 4 samples a step, fitted for each step count and seed; each fit is then analysed twice on its own
checkpoint (``fitting.open_fit``), ``fitting.optimize.POLISH`` off and on, at the same analysis seeds. It prints each
fit's answers, sigmas and distances in sigmas, the RMSE and the share within two sigma per parameter, and writes a
JSON record.

    python benchmarks/polish_constants.py --steps 60,150,400 --seeds 1,2,4,5 --out /tmp/polish --results DIR

A folder of ``--out`` that already holds a finished fit of the same config is analysed again, not refitted.

    python benchmarks/polish_constants.py --step-noise 60:5 --out /tmp/polish --results DIR

instead measures the noise of one Gauss-Newton step from that fit's answer: six estimates at each pair of samples per
pixel (tangents, residual), their spread beside the spread the step's covariance predicts (``polish_step_noise.json``).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests" / "fitting"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

import numpy as np  # noqa: E402

from records import machine, write_record  # noqa: E402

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


def step_noise(folder: Path, steps: int, seed: int, repeats: int = 6) -> list:
    """[{tangent_spp, residual_spp, mean, spread, predicted}]: ``repeats`` estimates of the first Gauss-Newton step
    from the answer of the fit in ``folder`` (fitted first if it holds none), per channel."""
    from fitting import FitError, fit, open_fit
    from fitting.polish import normal_equations, polished_keys

    try:
        run = open_fit(config(steps, seed), folder)
    except FitError:
        fit(config(steps, seed), folder, overwrite=True)
        run = open_fit(config(steps, seed), folder)
    answers = {key: np.asarray(value, np.float64) for key, value in run.answers().items()}
    keys = polished_keys(run.problem)
    rows = []
    for tangent_spp, residual_spp in ((16, 32), (16, 128), (64, 32), (64, 128)):
        found, predicted = [], []
        for r in range(repeats):
            normal, gradient, covariance = normal_equations(run.problem, answers, keys, tangent_spp, residual_spp,
                                                            1000 * r + 17)
            inverse = np.linalg.inv(normal)
            found.append(-inverse @ gradient)
            predicted.append(np.sqrt(np.diag(inverse @ covariance @ inverse)))
        found = np.array(found)
        rows.append({"tangent_spp": tangent_spp, "residual_spp": residual_spp, "channels": [fp.name for fp in keys],
                     "mean": found.mean(axis=0).tolist(), "spread": found.std(axis=0, ddof=1).tolist(),
                     "predicted": np.mean(predicted, axis=0).tolist()})
        print(f"tangents {tangent_spp:3d} spp, residual {residual_spp:3d} spp:  step "
              + ", ".join(f"{n} {m:+.4f} spread {sp:.4f} predicted {pr:.4f}"
                          for n, m, sp, pr in zip(rows[-1]["channels"], *(rows[-1][k] for k in
                                                                         ("mean", "spread", "predicted")))),
              flush=True)
    return rows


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
    parser.add_argument("--step-noise", metavar="STEPS:SEED", help="measure one step's noise from that fit instead")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    if args.step_noise:
        steps, seed = (int(x) for x in args.step_noise.split(":"))
        rows = step_noise(args.out / f"gold_{steps}_{seed}", steps, seed)
        write_record(args.results, "polish_step_noise.json", {
            "benchmark": "polish_constants --step-noise", "command": " ".join(sys.argv), "machine": machine(),
            "seconds": time.perf_counter() - t0, "fit_steps": steps, "seed": seed, "rows": rows})
        return 0
    fits = []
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
    write_record(args.results, "polish_constants.json", {
        "benchmark": "polish_constants", "command": " ".join(sys.argv), "machine": machine(),
        "seconds": time.perf_counter() - t0, "truth": TRUTH, "summary": table, "fits": fits})
    return 0


if __name__ == "__main__":
    sys.exit(main())
