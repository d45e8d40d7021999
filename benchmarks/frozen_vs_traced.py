"""The frozen step against the traced one, step by step: the first step where their losses or gradients part.

At every step both paths evaluate the same latents, views and seeds: the frozen ``ViewLoss`` (recorded once
per ladder level, then replayed) and a traced one; the fit then moves on with the traced gradients, so the
two never drift apart through their own rounding and a difference is the step's own. The ladder changes
level halfway (progress = step / steps), so a replay after ``set_level`` is compared too.

    python benchmarks/frozen_vs_traced.py                       # the tests' tiny sphere, 4-8 ladder, 300 steps
    python benchmarks/frozen_vs_traced.py --case metalness --steps 200   # the benchmark's metalness sphere

Prints a line every ``--every`` steps and at every step that differs by more than ``--tolerance`` (the
gradient's largest texel difference over its largest texel, or the loss's relative difference), then the
first such step, or that there was none. Nothing is written.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "fitting"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)
import drjit as dr  # noqa: E402
import numpy as np  # noqa: E402

from fitting import config_from_dict, losses  # noqa: E402
from fitting.latents import Latents  # noqa: E402
from fitting.problem import Problem  # noqa: E402
from fitting.resample import level_for  # noqa: E402
from fitting.step import ViewLoss, render_loss, step_views  # noqa: E402


def tiny_config(steps: int):
    from fit_fixtures import make_config, sphere_scene, stripes

    return make_config(sphere_scene(stripes()), ["roughness"], iterations=steps, start_resolution=4,
                       max_resolution=8)


def case_config(name: str, steps: int):
    import fit_vs_baseline

    case = fit_vs_baseline.CASES[name]()
    if case is None:
        sys.exit(f"frozen_vs_traced: {name}: its asset is not found (../shared/assets or $PBRFIT_ASSETS)")
    table = case["config"]
    table["fit"].update({"iterations": steps, "progress": False})
    return config_from_dict(table)


def loss_and_gradients(problem, latents, settings, step, view_loss, loss_fn, keep: bool = False):
    """One step's loss and latent gradients (numpy) through ``view_loss``; the latents' gradients are cleared
    unless ``keep`` (then the next Adam step takes them)."""
    views = step_views(settings.seed, step, len(problem.sensors), settings.views_per_step)
    loss = render_loss(problem, latents, views, settings.spp, settings.seed, step, loss_fn, view_loss)
    grads = {key: np.array(dr.grad(latents.latent(key)).numpy()) for key in latents.fitted}
    if not keep:
        latents.clear_gradients()
    return float(loss[0]), grads


def difference(loss_a, grads_a, loss_b, grads_b) -> float:
    """The larger of the losses' relative difference and the gradients' (largest texel difference / largest)."""
    worst = abs(loss_a - loss_b) / max(abs(loss_b), 1e-30)
    for key, g in grads_b.items():
        worst = max(worst, float(np.abs(grads_a[key] - g).max() / max(np.abs(g).max(), 1e-30)))
    return worst


def compare(config, steps: int, tolerance: float, every: int) -> tuple[int | None, float]:
    """The first step whose frozen and traced results differ by more than ``tolerance`` (None: none), and the
    largest difference seen."""
    problem = Problem.build(config)
    s = config.fit
    loss_fn = losses.get(s.loss)
    latents = Latents(problem.fitted, s.beta1, s.beta2, s.detail_decay)
    for fp in problem.fitted:
        latents.set_physical(fp, problem.start_value(fp), 0)
    frozen = ViewLoss(problem, loss_fn, s.spp, frozen=True)
    traced = ViewLoss(problem, loss_fn, s.spp, frozen=False)
    first, worst, t0 = None, 0.0, time.perf_counter()
    for step in range(steps):
        for fp in problem.fitted:
            level = level_for(step / steps, fp.levels) if fp.kind == "map" else 0
            if level != latents.levels[fp.key]:
                latents.set_level(fp, level)
                print(f"step {step}: {fp.name} to level {level} ({fp.levels[level]}²)")
        loss_f, grads_f = loss_and_gradients(problem, latents, s, step, frozen, loss_fn)
        # The traced gradients stay on the latents: they move the fit.
        loss_t, grads_t = loss_and_gradients(problem, latents, s, step, traced, loss_fn, keep=True)
        diff = difference(loss_f, grads_f, loss_t, grads_t)
        worst = max(worst, diff)
        if diff > tolerance and first is None:
            first = step
        if diff > tolerance or step % every == 0:
            print(f"step {step}: loss frozen {loss_f:.7g} traced {loss_t:.7g}, difference {diff:.2e}, "
                  f"recordings {frozen.recordings}")
        latents.step({fp.key: s.lr if fp.kind == "map" else s.constant_lr for fp in problem.fitted})
    print(f"{steps} steps in {time.perf_counter() - t0:.0f} s; frozen recordings {frozen.recordings}")
    frozen.release()
    return first, worst


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--case", default="tiny", choices=["tiny", "waterbottle", "metalness", "height",
                                                            "height_course"],
                        help="tiny, or a case of benchmarks/fit_vs_baseline.py")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--tolerance", type=float, default=1e-4)
    parser.add_argument("--every", type=int, default=50)
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT / "benchmarks"))
    config = tiny_config(args.steps) if args.case == "tiny" else case_config(args.case, args.steps)
    first, worst = compare(config, args.steps, args.tolerance, args.every)
    print(f"largest difference: {worst:.2e}")
    if first is None:
        print(f"the frozen and traced steps agree within {args.tolerance:g} at every one of {args.steps} steps")
    else:
        print(f"the frozen and traced steps first part at step {first}")


if __name__ == "__main__":
    main()
