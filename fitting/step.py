"""One differentiable step's work: which views, which seeds, and the loss with its gradient on the latents.

``render_loss`` puts each fitted parameter's physical value into the scene as
a gradient-tracking *leaf*, renders the step's views one at a time (forward
and backward seeds derived from (seed, step, view) and different from each
other, so the adjoint's noise is independent of the residual's and the L2
gradient stays unbiased), accumulates the loss's gradient on those leaves, and
finally carries it through each mapping to its latent (Dr.Jit's chain rule,
no host copy). One view's graph is alive at a time, so memory does not grow
with the views per step.
"""
from __future__ import annotations

import numpy as np

import drjit as dr
import mitsuba as mi


def step_seeds(seed: int, step: int, view: int) -> tuple[int, int]:
    """Forward and backward render seeds for (seed, step, view): distinct and decorrelated."""
    base = (seed * 1_000_003 + step * 1_009 + view * 17) % (2 ** 31 - 1)
    return int(base * 2 + 1), int(base * 2 + 2)


def step_views(seed: int, step: int, count: int, per_step: int) -> list[int]:
    """The views of one step, drawn from a generator seeded by (seed, step): a resumed fit draws the same."""
    rng = np.random.default_rng([seed, step])
    k = count if per_step <= 0 or per_step >= count else per_step
    return sorted(rng.choice(count, size=k, replace=False).tolist())


def render_loss(problem, latents, views, spp: int, seed: int, step: int, loss_fn):
    """The mean loss over ``views`` (a Dr.Jit scalar, not read back); gradients land on the latents."""
    values, leaves, widths = {}, {}, {}
    for fp in problem.fitted:
        value = fp.scene_value(latents.physical(fp.key))
        leaf = dr.detach(value)
        dr.enable_grad(leaf)
        values[fp.key], leaves[fp.key] = value, leaf
        if fp.kind == "map":
            widths[fp.key] = fp.shape_at(latents.levels[fp.key])[1]
    problem.put(leaves, widths)
    total = mi.Float(0.0)
    for v in views:
        s_fwd, s_bwd = step_seeds(seed, step, v)
        image = mi.render(problem.scene, problem.params, sensor=problem.sensors[v], seed=s_fwd, seed_grad=s_bwd,
                          spp=spp)
        loss = loss_fn(image, problem.target_tensors[v]) / len(views)
        dr.backward(loss)
        total += dr.detach(loss)
    # Chain rule from the scene values to the latents, in one backward traversal.
    for key, value in values.items():
        dr.set_grad(value, dr.grad(leaves[key]))
        dr.enqueue(dr.ADMode.Backward, value)
    dr.traverse(dr.ADMode.Backward)
    return total


__all__ = ["step_seeds", "step_views", "render_loss"]
