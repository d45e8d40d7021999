"""The hand-written baseline: the loop a Mitsuba user writes from the tutorials (issue 5), for the benchmark.

One 256² map per parameter (started at 0.5, or at the config's ``fit.init`` where it names one, as pbrfit
starts there), MSE on raw radiance, ``mi.ad.Adam``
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

from .problem import Problem
from .resample import resize


def baseline_fit(config, seconds: float, resolution: int = 256, lr: float = 0.05, spp: int = 8,
                 max_steps: int = 100_000) -> dict:
    """Run the naive loop for ``seconds`` (compilation excluded); return its error history and maps."""
    problem = Problem.build(config)
    params = problem.params
    opt = mi.ad.Adam(lr=lr)
    init = config.fit.init
    for fp in problem.fitted:
        shape = (resolution, resolution, fp.channels) if fp.kind == "map" else None
        given = fp.name in init or fp.key in init
        if shape:
            start = resize(problem.start_value(fp), shape[:2]) if given else np.full(shape, 0.5)
            opt[fp.key] = mi.TensorXf(np.ascontiguousarray(np.clip(start, 0.0, 1.0), np.float32).reshape(shape))
        else:
            value = np.asarray(problem.start_value(fp), np.float64).ravel() if given else np.full(fp.channels, 0.5)
            opt[fp.key] = type(params[fp.key])(*[float(v) for v in value[: fp.channels]])
    # The one concession: a bump height's `scale` follows the map's resolution (as pbrfit does), or a
    # 256² map could not even express the target's slopes and the comparison would measure a convention.
    for fp in problem.fitted:
        if fp.companion_key:
            params[fp.companion_key] = mi.Float(fp.companion_value(resolution))
    params.update(opt)

    def errors(resolved=False):
        return problem.map_errors({fp.key: np.asarray(opt[fp.key].numpy(), np.float64) for fp in problem.fitted},
                                resolved=resolved)

    def step(i):
        sensor = problem.sensors[i % len(problem.sensors)]
        image = mi.render(problem.scene, params, sensor=sensor, spp=spp, seed=i)
        loss = dr.mean(dr.square(image - problem.target_tensors[i % len(problem.sensors)]).array)
        dr.backward(loss)
        opt.step()
        for fp in problem.fitted:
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
    # The clock counts the steps only: the map errors recorded after each step (host copies of every map,
    # resampled to the metric grid) are not the loop's work, as pbrfit's metrics are not charged to it either.
    # (Until this was fixed they were charged: the loop lost a share of its steps to being measured.)
    elapsed, i = 0.0, 0
    while i < max_steps:
        t0 = time.perf_counter()
        loss = step(i)
        i += 1
        dr.sync_thread()
        elapsed += time.perf_counter() - t0
        history.append({"step": i, "t": elapsed, "loss": loss, "map_error": errors()})
        if elapsed >= seconds:
            break
    maps = {fp.name: np.asarray(opt[fp.key].numpy()) for fp in problem.fitted}
    resolved = errors(resolved=True)
    # The answer goes back into the scene without gradients: a scene still holding gradient-tracking maps makes
    # any later forward-mode render in this process fail (``fitting.forward``: Dr.Jit refuses it).
    for fp in problem.fitted:
        params[fp.key] = dr.detach(opt[fp.key])
    params.update()
    return {"history": history, "maps": maps, "steps": i, "seconds": history[-1]["t"],
            "final": history[-1]["map_error"], "rmse_resolved": resolved, "problem": problem}


__all__ = ["baseline_fit"]
