"""Texture-gradient scatter on the LLVM backend: which reduction mode pays, at which map size (issue 14).

In the adjoint pass, every texture lookup's gradient is added into the texels
by a ``scatter_add``; many lanes hit the same texel, so the reduction strategy
matters. Two measurements, each interleaved over repeats, medians reported:

- ``gather``: the isolated pattern: 128² x 8 x 3 bilinear-like lookups (4 gathers
  each, at random texels) into an N² map, ``dr.backward``, the gradient
  evaluated; the adjoint scatter's mode is the gather's ``mode`` argument
  (``Auto``, ``Local``, ``Direct``, ``Expand``).
- ``render``: the real thing: a prb render (128², 8 spp, depth 3) of a sphere
  with an N² roughness map and its backward pass, with the JIT flag
  ``ScatterReduceLocal`` on (Dr.Jit's default) and off. Mitsuba's texture
  lookups choose their own mode (``Auto``), so this flag is the knob a fit has.

    python benchmarks/scatter_modes.py            # about 1 minute here
Writes ``docs/results/scatter_modes.json``.
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "fitting"))

import materials  # noqa: F401,E402
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from step_throughput import timed  # noqa: E402  (one synchronised timer for both benchmarks)

SIZES = (64, 256, 1024, 2048)
LOOKUPS = 128 * 128 * 8 * 3


def gather_backward(texels: int, mode) -> float:
    source = dr.full(mi.Float, 0.5, texels)
    dr.enable_grad(source)
    rng = np.random.default_rng(1)
    index = mi.UInt32(rng.integers(0, texels, LOOKUPS, dtype=np.uint32))
    total = mi.Float(0)
    for offset in range(4):  # a bilinear lookup's four texels
        total += dr.gather(mi.Float, source, (index + offset) % texels, mode=mode)
    loss = dr.mean(dr.square(total))

    def run():
        dr.backward(loss, flags=dr.ADFlag.ClearNone)
        dr.eval(dr.grad(source))
        dr.clear_grad(source)
    return timed(run)


def render_backward(n: int, local: bool, problem) -> float:
    dr.set_flag(dr.JitFlag.ScatterReduceLocal, local)
    try:
        key = problem.fitted[0].key
        leaf = mi.TensorXf(np.full((n, n, 1), 0.4, np.float32))
        dr.enable_grad(leaf)
        problem.put({key: leaf}, {key: n})

        def run():
            image = mi.render(problem.scene, problem.params, sensor=problem.sensors[0], spp=8, seed=5)
            dr.backward(dr.mean(dr.square(image - problem.target_tensors[0]).array))
            dr.eval(dr.grad(leaf))
        return timed(run)
    finally:
        dr.set_flag(dr.JitFlag.ScatterReduceLocal, True)


def main():
    from fit_fixtures import make_config, sphere_scene, stripes
    from fitting.problem import Problem

    repeats = 5
    record = {"machine": f"{os.cpu_count()}-core {platform.machine()} CPU, shared", "lookups": LOOKUPS,
              "gather_ms": {}, "render_ms": {}}
    modes = {"Auto": dr.ReduceMode.Auto, "Local": dr.ReduceMode.Local, "Direct": dr.ReduceMode.Direct,
             "Expand": dr.ReduceMode.Expand}
    for n in SIZES:
        times = {name: [] for name in modes}
        for _ in range(repeats + 1):  # the first round compiles
            for name, mode in modes.items():
                times[name].append(gather_backward(n * n, mode))
        record["gather_ms"][n] = {name: round(statistics.median(t[1:]) * 1e3, 2) for name, t in times.items()}
        print(f"gather {n:5d}²: " + "  ".join(f"{k} {v:7.2f}" for k, v in record["gather_ms"][n].items()),
              flush=True)
    for n in SIZES:
        config = make_config(sphere_scene(stripes(n)), ["roughness"], res=128, views=1, start_resolution=n,
                             max_resolution=n, spp=8)
        config.scene.max_depth = 3
        config.target.spp = 8
        problem = Problem.build(config)
        times = {"local": [], "direct": []}
        for _ in range(repeats + 1):
            times["local"].append(render_backward(n, True, problem))
            times["direct"].append(render_backward(n, False, problem))
        record["render_ms"][n] = {k: round(statistics.median(t[1:]) * 1e3, 1) for k, t in times.items()}
        print(f"render {n:5d}²: ScatterReduceLocal on {record['render_ms'][n]['local']:7.1f}  "
              f"off {record['render_ms'][n]['direct']:7.1f} ms", flush=True)
    out = ROOT / "docs" / "results" / "scatter_modes.json"
    out.write_text(json.dumps(record, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
