"""The hand-written baseline: the loop a Mitsuba user writes from the tutorials (issue 5), for the benchmark.

One 256² map per parameter (started at 0.5), MSE on raw radiance, ``mi.ad.Adam``
at a fixed rate, a clamp into [0, 1] after each step, one view per step (the
views in turn), 8 spp, ``seed = step`` (Mitsuba derives the backward seed).
It shares pbrfit's scene, cameras, targets and metric (map RMSE over the seen
texels at the same metric resolution), so the two are compared on equal terms;
like pbrfit, it gets a ``bump`` height's ``scale`` adjusted to its map's resolution.
"""
from __future__ import annotations

import time

import numpy as np

import mitsuba as mi
import drjit as dr

from .metrics import map_rmse
from .optimize import _Setup, set_companions


def baseline_fit(config, seconds: float, resolution: int = 256, lr: float = 0.05, spp: int = 8,
                 max_steps: int = 100_000) -> dict:
    """Run the naive loop for ``seconds`` (compilation excluded); return its error history and maps."""
    setup = _Setup(config, None, reuse_targets=False)
    params = setup.params
    opt = mi.ad.Adam(lr=lr)
    for fp in setup.fitted:
        shape = (resolution, resolution, fp.channels) if fp.kind == "map" else None
        opt[fp.key] = mi.TensorXf(np.full(shape, 0.5, np.float32)) if shape else type(params[fp.key])(0.5)
    # The one concession: a bump height's `scale` follows the map's resolution (as pbrfit does), or a
    # 256² map could not even express the target's slopes and the comparison would measure a convention.
    for fp in setup.fitted:
        set_companions(params, fp, resolution)
    params.update(opt)

    def errors():
        out = {}
        for fp in setup.fitted:
            if fp.truth is None:
                continue
            value = np.asarray(opt[fp.key].numpy(), np.float64)
            truth = fp.truth_metric if fp.kind == "map" else fp.truth
            out[fp.name] = map_rmse(value, truth, fp.metric_coverage, fp.metric_shape, fp.offset_invariant)["rmse"]
        return out

    def step(i):
        sensor = setup.sensors[i % len(setup.sensors)]
        image = mi.render(setup.scene, params, sensor=sensor, spp=spp, seed=i)
        loss = dr.mean(dr.square(image - setup.target_tensors[i % len(setup.sensors)]).array)
        dr.backward(loss)
        opt.step()
        for fp in setup.fitted:
            opt[fp.key] = dr.clip(opt[fp.key], 0.0, 1.0)  # the clamp after each step
        params.update(opt)
        return float(loss.numpy().ravel()[0])

    # Compile before the clock starts, then start again from the initial maps with a fresh optimiser.
    start = {k: type(opt[k])(np.asarray(opt[k].numpy())) for k in opt.keys()}
    step(10_000_019)
    opt = mi.ad.Adam(lr=lr, params=start)
    params.update(opt)
    dr.sync_thread()

    history = [{"step": 0, "t": 0.0, "map_error": errors()}]
    t0 = time.perf_counter()
    i = 0
    while i < max_steps:
        loss = step(i)
        i += 1
        dr.sync_thread()
        now = time.perf_counter() - t0
        history.append({"step": i, "t": now, "loss": loss, "map_error": errors()})
        if now >= seconds:
            break
    maps = {fp.name: np.asarray(opt[fp.key].numpy()) for fp in setup.fitted}
    resolved = {fp.name: map_rmse(maps[fp.name], fp.truth_metric, fp.metric_coverage, fp.metric_shape,
                                  fp.offset_invariant, mask=fp.resolved)["rmse"]
                for fp in setup.fitted if fp.truth is not None and fp.kind == "map" and fp.resolved.any()}
    return {"history": history, "maps": maps, "steps": i, "seconds": history[-1]["t"],
            "final": history[-1]["map_error"], "rmse_resolved": resolved, "setup": setup}


__all__ = ["baseline_fit"]
