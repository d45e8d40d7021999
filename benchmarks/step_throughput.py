"""Fit-step throughput: pbrfit's step against a forward render and the tutorial loop's step (issue 14).

One interleaved run on one scene (a sphere with a 64² roughness map under the
procedural sky, prb at depth 3, one view per step), at 64², 128² and 256² and
at 2, 8 and 32 spp. At each setting, after everything has been compiled (each
piece runs twice first), rounds of four are timed in turn, so that a change
in the shared machine's load hits all three alike (each timed on its own copy of
the scene, and in each round each runs twice untimed right before its timed call,
as a fit's steps follow one another):

- ``pbrfit``: ``FitRun.step`` as the fit runs it (frozen, the default), timed by
  the fit's own clock (``FitState.elapsed``: metrics are not in it); ``host`` is
  its time outside kernels (what replaying still costs in Python and launches);
- ``pbrfit_traced``: the same step with freezing off (Python traced every step);
- ``forward``: ``mi.render`` of the same view at the same spp, no gradients;
- ``tutorial``: the loop from Mitsuba's tutorials (``fitting/baseline.py``):
  render with the scene's parameters, L2, ``dr.backward``, ``mi.ad.Adam`` step, clamp,
  ``params.update``.

Every time ends with ``dr.sync_thread()``. The split of the traced step comes
from one more, instrumented, traced step per round whose phases are synchronised one by one
(forward: mapping, ``put`` and the primal render; backward: loss, ``dr.backward``
and the chain to the latents; optimiser: Adam and the iterate average; metrics:
the map error against the truth, divided by ``METRICS_EVERY`` because it runs
once every that many steps). Within a phase, ``kernels`` is the sum of the
execution times that ``dr.kernel_history()`` reports, and ``host`` the rest of
the phase's wall time: tracing Python, code generation's cache look-ups and
launches ("trace" in the summary).

The default run takes about 4 minutes on a 2-core shared CPU (3 rounds at
256², 5 below; say ``--rounds`` for more). Writes ``docs/results/step_throughput.json``.

    python benchmarks/step_throughput.py
    python benchmarks/step_throughput.py --sizes 128 --spps 8 --rounds 9 --out /tmp/t.json
    python benchmarks/step_throughput.py --param base_color --sizes 128 --spps 8 --out /tmp/colour.json

``--param base_color`` fits a 64² base-colour map (a 3-channel texture, whose bitmap stores a copy of the
map put into it) on a dielectric sphere of roughness 0.4 instead of the roughness map.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "fitting"))

import materials  # noqa: F401,E402  (picks libLLVM before Mitsuba)
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from fit_fixtures import colour_sphere_scene, make_config, sphere_scene, stripes  # noqa: E402
from fitting import optimize  # noqa: E402
from fitting.optimize import FitRun, _compile  # noqa: E402
from fitting.problem import Problem  # noqa: E402
from fitting.step import step_seeds  # noqa: E402

MAP_RESOLUTION = 64


#: The fitted parameter and its scene: a 1-channel roughness map, or a 3-channel base-colour map.
SCENES = {"roughness": lambda: sphere_scene(stripes(MAP_RESOLUTION)),
          "base_color": lambda: colour_sphere_scene(MAP_RESOLUTION)}


def problem_at(resolution: int, spp: int, param: str = "roughness") -> Problem:
    """The benchmark's scene at one image size and spp (4 views, targets at 16 spp)."""
    config = make_config(SCENES[param](), [param], res=resolution, views=4,
                         iterations=10 ** 6, spp=spp, views_per_step=1, start_resolution=MAP_RESOLUTION,
                         max_resolution=MAP_RESOLUTION)
    config.scene.max_depth = 3
    config.target.spp = 16
    return Problem.build(config)


def timed(fn) -> float:
    """Seconds of ``fn()``, from a synchronised start to a synchronised end."""
    dr.sync_thread()
    t0 = time.perf_counter()
    fn()
    dr.sync_thread()
    return time.perf_counter() - t0


# ---------------------------------------------------------------------------- the three timed things
class PbrfitStep:
    """``FitRun.step``, frozen (the default) or traced; ``kernels`` keeps the last step's kernel seconds."""

    def __init__(self, problem: Problem, frozen: bool):
        self.run = FitRun(problem)
        self.run.view_loss.frozen = frozen
        self.run.start()
        self.kernels = 0.0

    def compile(self):
        _compile(self.run)

    def __call__(self) -> float:
        before = self.run.state.elapsed
        dr.kernel_history()  # drop what came before
        self.run.step()
        self.kernels = sum(k.get("execution_time", 0.0) for k in dr.kernel_history()) / 1e3
        return self.run.state.elapsed - before

    def split(self) -> dict:
        """One step in synchronised phases; per phase its wall seconds and kernel seconds."""
        run, problem = self.run, self.run.problem
        latents, settings = run.latents, run.settings
        view = run.state.step % len(problem.sensors)
        phases, scratch = {}, {}

        def forward():
            inputs = {key: latents.latent(key) for key in latents.fitted}
            values, leaves = {}, {}
            for fp in problem.fitted:
                values[fp.key] = fp.scene_value(fp.mapping.forward(inputs[fp.key]))
                leaves[fp.key] = dr.detach(values[fp.key])
                dr.enable_grad(leaves[fp.key])
            widths = {fp.key: fp.shape_at(latents.levels[fp.key])[1] for fp in problem.fitted if fp.kind == "map"}
            problem.put(leaves, widths)
            image = mi.render(problem.scene, problem.params, sensor=problem.sensors[view],
                              seed=dr.opaque(mi.UInt32, step_seeds(settings.seed, run.state.step, view)),
                              spp=settings.spp)
            dr.eval(image)
            scratch.update(image=image, values=values, leaves=leaves)

        def backward():
            loss = run.loss_fn(scratch["image"], problem.target_tensors[view])
            dr.backward(loss)
            for key, value in scratch["values"].items():
                dr.set_grad(value, dr.grad(scratch["leaves"][key]))
                dr.enqueue(dr.ADMode.Backward, value)
            dr.traverse(dr.ADMode.Backward)
            dr.eval({key: dr.grad(latents.latent(key)) for key in latents.fitted})
            scratch["loss"] = float(dr.detach(loss)[0])

        def optimiser():
            latents.step({key: settings.lr for key in latents.fitted})
            latents.fold_average(settings.averaging)

        def metrics():
            problem.map_errors(run.answers())

        dr.kernel_history()  # drop what came before
        for name, fn in (("forward", forward), ("backward", backward), ("optimiser", optimiser),
                         ("metrics", metrics)):
            wall = timed(fn)
            kernels = sum(k.get("execution_time", 0.0) for k in dr.kernel_history()) / 1e3
            scale = 1.0 / optimize.METRICS_EVERY if name == "metrics" else 1.0
            phases[name] = {"wall": wall * scale, "kernels": kernels * scale,
                            "host": max(wall - kernels, 0.0) * scale}
        return phases


class ForwardRender:
    def __init__(self, problem: Problem, spp: int):
        self.problem, self.spp, self.i = problem, spp, 0

    def __call__(self) -> float:
        self.i += 1
        with dr.suspend_grad():
            return timed(lambda: dr.eval(mi.render(self.problem.scene, sensor=self.problem.sensors[0],
                                                   spp=self.spp, seed=self.i)))


class TutorialStep:
    """fitting/baseline.py's step: render, L2, backward, mi.ad.Adam, clamp, update."""

    def __init__(self, problem: Problem, spp: int):
        self.problem, self.spp, self.i = problem, spp, 0
        self.params = problem.params
        self.opt = mi.ad.Adam(lr=0.05)
        for fp in problem.fitted:
            self.opt[fp.key] = mi.TensorXf(np.full((MAP_RESOLUTION, MAP_RESOLUTION, fp.channels), 0.5, np.float32))
        self.params.update(self.opt)

    def __call__(self) -> float:
        def step():
            p, i = self.problem, self.i % len(self.problem.sensors)
            image = mi.render(p.scene, self.params, sensor=p.sensors[i], spp=self.spp, seed=self.i)
            loss = dr.mean(dr.square(image - p.target_tensors[i]).array)
            dr.backward(loss)
            self.opt.step()
            for fp in p.fitted:
                self.opt[fp.key] = dr.clip(self.opt[fp.key], 0.0, 1.0)
            self.params.update(self.opt)
            float(loss[0])  # the tutorial prints its loss every step
        self.i += 1
        return timed(step)


# ---------------------------------------------------------------------------- one setting
def measure(resolution: int, spp: int, rounds: int, param: str = "roughness") -> dict:
    # Each step on its own copy of the scene: sharing one, each puts its own values into the others' textures
    # between their steps (a frozen colour fit's step then took as long as the traced one: 165 against 160 ms,
    # where on a scene of its own it takes 97 against 119 ms).
    problem = problem_at(resolution, spp, param)
    pbrfit, traced = PbrfitStep(problem, frozen=True), PbrfitStep(problem_at(resolution, spp, param), frozen=False)
    shared = problem_at(resolution, spp, param)
    forward, tutorial = ForwardRender(shared, spp), TutorialStep(shared, spp)
    # Compiled after both have started: a colour fit's start renders in forward mode, which Dr.Jit refuses while
    # another scene holds gradient-tracking values (fitting/colour_start.py), as a compiled step leaves its own.
    pbrfit.compile(), traced.compile()
    for _ in range(2):  # compile (and record) everything before any clock is read
        forward(), tutorial(), pbrfit(), traced(), traced.split()
    warm_recordings = pbrfit.run.view_loss.recordings
    times = {"pbrfit": [], "pbrfit_traced": [], "forward": [], "tutorial": []}
    frozen_kernels, splits = [], []
    # In each round every one of the four runs twice untimed, then once timed: the frozen step records again
    # when another of these has run in between (seen: its first call after the traced step's took a recording's
    # time, in one round of two or three, and as at a level's start, Dr.Jit records once more at the first replay
    # after that; alone, as in a fit, its recordings stay put: tests/fitting/test_frozen_step.py), and a fit's
    # steps follow one another. The untimed calls settle that, for all four alike.
    timed_recordings = 0
    for _ in range(rounds):
        pbrfit(), pbrfit()
        before = pbrfit.run.view_loss.recordings
        times["pbrfit"].append(pbrfit())
        timed_recordings += pbrfit.run.view_loss.recordings - before
        frozen_kernels.append(pbrfit.kernels)
        traced(), traced()
        times["pbrfit_traced"].append(traced())
        forward(), forward()
        times["forward"].append(forward())
        tutorial(), tutorial()
        times["tutorial"].append(tutorial())
        splits.append(traced.split())
    med = {name: statistics.median(values) for name, values in times.items()}
    split = {phase: {part: statistics.median(s[phase][part] for s in splits) for part in ("wall", "kernels", "host")}
             for phase in splits[0]}
    split["trace"] = sum(split[p]["host"] for p in ("forward", "backward", "optimiser"))
    frozen_host = statistics.median(t - k for t, k in zip(times["pbrfit"], frozen_kernels))
    recordings = pbrfit.run.view_loss.recordings
    # Each scene is its own set of kernels: let the next setting start from an empty cache.
    pbrfit.run.view_loss.release()
    del pbrfit, traced, forward, tutorial, problem, shared
    dr.flush_malloc_cache()
    return {"resolution": resolution, "spp": spp, "rounds": rounds, "ms": {k: v * 1e3 for k, v in med.items()},
            "ms_all": {k: [round(x * 1e3, 2) for x in v] for k, v in times.items()},
            "step_over_forward": med["pbrfit"] / med["forward"],
            "traced_over_forward": med["pbrfit_traced"] / med["forward"],
            "tutorial_over_forward": med["tutorial"] / med["forward"],
            "frozen_host_ms": round(frozen_host * 1e3, 3), "frozen_recordings": recordings,
            "frozen_recordings_in_timed_calls": timed_recordings,
            "split_ms": {k: ({p: round(x * 1e3, 3) for p, x in v.items()} if isinstance(v, dict) else
                             round(v * 1e3, 3)) for k, v in split.items()}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--spps", type=int, nargs="+", default=[2, 8, 32])
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds per setting (3 at 256²)")
    parser.add_argument("--param", choices=sorted(SCENES), default="roughness", help="the fitted map")
    parser.add_argument("--out", type=Path, help="default: docs/results/step_throughput.json (roughness), "
                                                 "step_throughput_<param>.json otherwise")
    args = parser.parse_args()
    if args.out is None:
        suffix = "" if args.param == "roughness" else f"_{args.param}"
        args.out = ROOT / "docs" / "results" / f"step_throughput{suffix}.json"
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    rows = []
    print(f"{'size':>5} {'spp':>4} {'pbrfit':>8} {'host':>6} {'traced':>8} {'forward':>8} {'tutorial':>8} "
          f"{'step/fwd':>8} | traced split: {'trace':>6} {'fwd':>6} {'bwd':>6} {'opt':>5} {'metr':>5}  (ms, medians)")
    for resolution in args.sizes:
        for spp in args.spps:
            rounds = min(args.rounds, 3) if resolution >= 256 and args.rounds == 5 else args.rounds
            row = measure(resolution, spp, rounds, args.param)
            rows.append(row)
            ms, sp = row["ms"], row["split_ms"]
            print(f"{resolution:>5} {spp:>4} {ms['pbrfit']:8.1f} {row['frozen_host_ms']:6.1f} "
                  f"{ms['pbrfit_traced']:8.1f} {ms['forward']:8.1f} {ms['tutorial']:8.1f} "
                  f"{row['step_over_forward']:8.2f} |               {sp['trace']:6.1f} {sp['forward']['wall']:6.1f} "
                  f"{sp['backward']['wall']:6.1f} {sp['optimiser']['wall']:5.1f} {sp['metrics']['wall']:5.2f}",
                  flush=True)
    record = {"machine": f"{os.cpu_count()}-core {platform.machine()} CPU, shared", "variant": mi.variant(),
              "scene": f"sphere, {MAP_RESOLUTION}² {args.param} map, prb depth 3, sky", "param": args.param,
              "scatter_reduce_local": bool(dr.flag(dr.JitFlag.ScatterReduceLocal)),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
