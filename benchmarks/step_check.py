"""Does a map's diagonal Gauss-Newton step say how far its answer is from the data's optimum? Checked along the step.

The uncertainty's ``distance`` term is the diagonal step ``(Jᵀr)_i / (JᵀJ)_ii``, squared from independent gradient
estimates (``fitting.uncertainty``). The diagonal misses two things: neighbouring texels share pixels (the
curvature along a smooth step is larger than the sum of its texels' own), and each texel's curvature is a mean of
a few dozen probe products, so a texel the probes understate reads as far off. Along the step itself both can be
measured: for two steps ``d1``, ``d2`` from independent gradient estimates, exact forward-mode tangents of
independent renders give ``d1ᵀ H d2`` (their noise cancels in expectation), and the diagonal's own account is
``d1ᵀ D d2``. Their ratio ``kappa`` is how many times the diagonal overstates the step's length along its own
direction (1: the diagonal is right); reported per map for the curvature as each texel's own and pooled with its
3 x 3 neighbours (``fitting.uncertainty.DISTANCE_POOL``).

    python benchmarks/step_check.py --fits DIR --case smooth --steps 2134 [--probes 4] [--results OUT]

``--fits`` is the ``--out`` folder of ``benchmarks/corpus.py``; the fit's checkpoint is read, nothing is written
into it. Near the optimum the steps are mostly their own noise, and ``kappa``'s estimate is then noise too (its
numerator's and denominator's signs say so: both should be positive).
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
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

import numpy as np  # noqa: E402


def load_fit(name: str, folder: Path, steps: int):
    """The corpus case's problem and the fit's answers (as its analysis starts from them), read from its folder."""
    from corpus import case_table
    from fitting import config_from_dict, open_fit
    from fitting.corpus import case

    run = open_fit(config_from_dict(case_table(case(name), 120, steps, None)), folder)
    return run.problem, run.released_estimates(), run.settings.spp


def gradients_and_curvature(problem, answers, spp: int, probes: int, estimates: int = 3):
    """Independent estimates of ``Jᵀr`` and the probes' diagonal ``JᵀJ``, rendered as the analysis renders them."""
    import mitsuba as mi

    from fitting.uncertainty import _leaves, probe_gradients, residual_gradient

    shapes = {fp.key: np.shape(answers[fp.key]) for fp in problem.fitted}
    leaves = _leaves(problem, answers)
    gradients = [{key: np.zeros(shape) for key, shape in shapes.items()} for _ in range(estimates)]
    curvature = {key: np.zeros(shape) for key, shape in shapes.items()}
    residual, count = 0.0, 0
    rng = np.random.default_rng(3)
    for v, sensor in enumerate(problem.sensors):
        target = problem.target_tensors[v]
        for e in range(estimates):
            r, found = residual_gradient(problem, leaves, shapes, sensor, target, 4 * spp, 40_000 + 31 * v + 2 * e)
            residual, count = residual + float(np.sum(r * r)), count + r.size
            for key, value in found.items():
                gradients[e][key] += value
        for p in range(probes):
            z = mi.TensorXf(rng.choice(np.array([-1.0, 1.0], np.float32), size=tuple(target.shape)))
            pair = probe_gradients(problem, leaves, shapes, sensor, [z, z], spp, 1000 + 97 * v + 13 * p)
            for key in curvature:
                curvature[key] += pair[0][key] * pair[1][key] / probes
    return leaves, gradients, curvature, residual / max(count, 1)


def curvature_along(problem, leaves, fp, direction_a, direction_b, spp: int) -> float:
    """``aᵀ H b`` summed over the fitted views: the tangent images of ``a`` and ``b`` from independent renders."""
    import mitsuba as mi

    from fitting.uncertainty import _widths, tangent_along

    shape = tuple(leaves[fp.key].shape)
    a, b = (mi.TensorXf(np.ascontiguousarray(d.reshape(shape), np.float32)) for d in (direction_a, direction_b))
    total = 0.0
    for v, sensor in enumerate(problem.sensors):
        total += float(np.sum(tangent_along(problem, leaves, fp, a, sensor, spp, 70_000 + 31 * v) *
                              tangent_along(problem, leaves, fp, b, sensor, spp, 71_000 + 31 * v)))
    problem.put(leaves, _widths(problem, leaves))
    return total


def check(name: str, folder: Path, steps: int, probes: int) -> dict:
    from fitting.uncertainty import DISTANCE_POOL, pooled_curvature

    t0 = time.perf_counter()
    problem, answers, spp = load_fit(name, folder, steps)
    leaves, gradients, curvature, noise = gradients_and_curvature(problem, answers, spp, probes)
    found = {"probes": probes, "maps": {}}
    for fp in problem.fitted:
        if fp.kind != "map":
            continue
        span = fp.mapping.hi - fp.mapping.lo
        prior = 12.0 / span ** 2 * noise  # the uniform prior's precision on the loss's scale
        entry = found["maps"][fp.name] = {"shape": list(np.shape(answers[fp.key]))}
        for label, pool in (("own", 0), ("pooled", max(DISTANCE_POOL, 1))):
            diagonal = pooled_curvature(curvature[fp.key], pool) + prior
            steps_ab = [np.clip(-g[fp.key] / diagonal, -span, span) for g in gradients[:2]]
            along = curvature_along(problem, leaves, fp, *steps_ab, spp)
            by_diagonal = float(np.sum(diagonal * steps_ab[0] * steps_ab[1]))
            entry[label] = {"curvature_along_step": along, "diagonal_along_step": by_diagonal,
                            "kappa": along / by_diagonal if by_diagonal > 0 and along > 0 else None}
    found["seconds"] = time.perf_counter() - t0
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fits", type=Path, required=True, help="the --out folder of a corpus run")
    parser.add_argument("--case", required=True)
    parser.add_argument("--steps", type=int, required=True, help="the step count the fit ran with")
    parser.add_argument("--probes", type=int, default=4, help="random probes per view for the diagonal (analysis: 4)")
    parser.add_argument("--results", type=Path, default=None, help="folder for step_check.json")
    args = parser.parse_args(argv)
    folder = args.fits / args.case
    if not (folder / "checkpoint").is_dir():
        raise SystemExit(f"pbrfit: error: {folder}: no fit checkpoint here (--fits is the --out folder of "
                         "benchmarks/corpus.py, which holds one folder per case)")
    found = check(args.case, folder, args.steps, args.probes)
    for name, entry in found["maps"].items():
        for label in ("own", "pooled"):
            e = entry[label]
            kappa = f"{e['kappa']:.2f}" if e["kappa"] is not None else "n/a (noise: a non-positive sum)"
            print(f"{args.case} {name} {entry['shape'][0]}x{entry['shape'][1]}, curvature {label}: along the step "
                  f"{e['curvature_along_step']:.3e}, the diagonal's account {e['diagonal_along_step']:.3e}; "
                  f"kappa {kappa}")
    if args.results:
        args.results.mkdir(parents=True, exist_ok=True)
        record = {"benchmark": "step_check", "command": " ".join(sys.argv), "case": args.case, "steps": args.steps,
                  "machine": platform.processor() or platform.machine(), **found}
        (args.results / "step_check.json").write_text(json.dumps(record, indent=2))
        print(f"wrote {args.results / 'step_check.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
