"""One differentiable step's work: which views, which seeds, and the loss with its gradient on the latents.

``render_loss`` renders the step's views one at a time. For each view it maps
every latent to its physical value, puts that into the scene as a
gradient-tracking *leaf*, renders (Mitsuba derives the adjoint pass's seed from
the primal's by a hash, so the adjoint's noise is independent of the
residual's and the L2 gradient stays unbiased), backpropagates the loss to the
leaves and carries the gradient through each mapping to its latent (Dr.Jit's
chain rule, no host copy). One view's graph is alive at a time.

The render, loss and backward pass to the leaves can be *frozen* (``dr.freeze``,
on by default: ``fitting.optimize.FROZEN``, ``PBRFIT_FREEZE=0`` turns it off):
their kernels recorded once and replayed on later steps without tracing Python
again. A replay computes what tracing computes, step by step, across ladder
levels (``benchmarks/frozen_vs_traced.py``: within 4e-7 over 200 steps of the
metalness sphere, docs/performance.md). Putting the leaves into
the scene stays outside the recording: with Dr.Jit 1.5.0, a texture's
``parameters_changed`` recorded inside it crashed a fit whose map had its
texture's own resolution. The seed is an opaque
``UInt32`` and the view's sensor and target are arguments, so a new seed, view
or learning rate replays the same recording; a ladder level changes the maps'
shapes and gets its own recording.

The recordings must die outside any frozen call. A frozen function holds the
bound method ``self._body``, which holds ``self``, which holds the recordings:
a reference cycle, freed only by Python's cyclic collector, at whatever
allocation triggers it. Measured with Dr.Jit 1.5.0: when that happened inside
the *next* fit's frozen call, the heap was corrupted (a segfault in a JIT
kernel, "malloc(): invalid next size"). So ``release()`` drops them explicitly
(the fit calls it when it ends), and a first recording collects any stale
cycle before it starts (docs/performance.md).
"""
from __future__ import annotations

import gc

import numpy as np

import drjit as dr
import mitsuba as mi


def step_seeds(seed: int, step: int, view: int) -> int:
    """The primal render seed for (seed, step, view), decorrelated across all three."""
    return int((seed * 1_000_003 + step * 1_009 + view * 17) % (2 ** 31 - 1)) * 2 + 1


def step_views(seed: int, step: int, count: int, per_step: int) -> list[int]:
    """The views of one step, drawn from a generator seeded by (seed, step): a resumed fit draws the same."""
    rng = np.random.default_rng([seed, step])
    k = count if per_step <= 0 or per_step >= count else per_step
    return sorted(rng.choice(count, size=k, replace=False).tolist())


class ViewLoss:
    """The per-view body of a step, for one problem: ``(latents, target, sensor, seed) -> (loss, gradients)``.

    Three parts: the latents' mappings to leaves put into the scene (traced: a few small kernels), the render,
    loss and backward pass to the leaves (frozen: where nearly all the tracing is), and the chain from the
    leaves' gradients to the latents (traced)."""

    def __init__(self, problem, loss_fn, spp: int, frozen: bool = True, scene_values=None):
        self.problem, self.loss_fn, self.spp, self.frozen = problem, loss_fn, spp, frozen
        # ``scene_values(latents) -> {key: scene value}``, attached to the latents: how a latent becomes what the
        # scene takes (default: the parameter's mapping, then ``render_value``; the refit of region constants
        # gathers its few values into a texture instead, ``fitting.refine``).
        self.scene_values = scene_values or self._mapped
        self._recordings = {}
        self._primed = False

    def function(self, scene, latents: dict, widths: dict, target, sensor, seed, weight):
        if self.frozen and not self._primed:
            # One plain render before the first recording. A scene whose glTF mesh emits through a texture could
            # not be recorded before it had been rendered once ("the frozen function included a virtual function
            # call ... no such object instance was found in the function's inputs", Dr.Jit 1.5.0): a fresh fit
            # renders its synthetic targets first, but a resumed fit reads them from its folder, and failed at its
            # first step (WaterBottle's --resume; tests/fitting/test_checkpoint.py).
            mi.render(scene, sensor=sensor, spp=1, seed=0)
            self._primed = True
        values, leaves = self._leaves(latents)
        # Outside the recording: a texture's ``parameters_changed`` inside it crashed a fit (a map fitted at
        # its texture's own resolution, Dr.Jit 1.5.0, docs/performance.md).
        self.problem.put(leaves, widths)
        loss = self._render_backward(latents)(scene, leaves, target, sensor, seed, weight)
        # The leaves' gradients are read after the call, not returned by it. A 3-channel bitmap stores a copy
        # of the leaf put into it (Dr.Jit 1.5's texture under Mitsuba 3.9's ``bitmap``), and the edge from the
        # leaf to that copy is made here, outside the recording: inside a frozen call the copy's gradient is
        # not yet on the leaf (``dr.grad(leaf)`` there read zero, and every frozen colour map stayed at its
        # start), while the frozen call carries it over that edge to the leaf when it returns (measured: the
        # same maps and losses as the traced step, tests/fitting/test_frozen_step.py).
        return loss, self._chain(latents, values, {key: dr.grad(leaf) for key, leaf in leaves.items()})

    def _render_backward(self, latents: dict):
        """The render-to-leaf-gradient body, frozen once per set of latent shapes (one recording per ladder
        level): a replay at other shapes would read a texture with the old resolution baked into its kernels."""
        if not self.frozen:
            return self._body
        shapes = tuple((key, tuple(value.shape)) for key, value in latents.items())
        if shapes not in self._recordings:
            if not self._recordings:
                gc.collect()  # a stale recording of an earlier fit must not be freed inside this one's (see above)
            # ``state_fn``: the recording belongs to this problem (two fits in one process must never share one:
            # seen, a second fit replayed kernels bound to the first one's freed scene and crashed).
            owner = id(self)
            self._recordings[shapes] = dr.freeze(self._body, warn_after=50, state_fn=lambda *a, **k: (owner,))
        return self._recordings[shapes]

    def release(self):
        """Drop the recordings now, outside any frozen call (see the module docstring); a later call re-records."""
        self._recordings.clear()

    @property
    def recordings(self) -> int:
        """How many times the frozen bodies were recorded (the rest of the calls replayed)."""
        return sum(f.n_recordings for f in self._recordings.values())

    def _mapped(self, latents: dict) -> dict:
        return {fp.key: fp.render_value(fp.mapping.forward(latents[fp.key]))
                for fp in self.problem.fitted if fp.key in latents}

    def _leaves(self, latents: dict) -> tuple[dict, dict]:
        """Each latent's scene value (attached to the latent) and a detached, gradient-tracking copy of it."""
        values, leaves = self.scene_values(latents), {}
        for key, value in values.items():
            leaf = dr.detach(value)
            dr.enable_grad(leaf)
            leaves[key] = leaf
        return values, leaves

    def _body(self, scene, leaves: dict, target, sensor, seed, weight):
        # The scene is an argument (not reached through ``self``) so that a frozen call traverses its variables.
        image = mi.render(scene, self.problem.params, sensor=sensor, seed=seed, spp=self.spp)
        loss = self.loss_fn(image, target) * weight
        dr.backward(loss)
        return dr.detach(loss)

    @staticmethod
    def _chain(latents: dict, values: dict, grads: dict) -> dict:
        """Carry the leaves' gradients through each mapping to its latent (Dr.Jit's chain rule)."""
        for key, value in values.items():
            dr.set_grad(value, grads[key])
            dr.enqueue(dr.ADMode.Backward, value)
        dr.traverse(dr.ADMode.Backward)
        return {key: dr.grad(latents[key]) for key in latents}


def render_loss(problem, latents, views, spp: int, seed: int, step: int, loss_fn, view_loss: ViewLoss | None = None):
    """The mean loss over ``views`` (a Dr.Jit scalar, not read back); gradients land on the latents."""
    total = mi.Float(0.0)
    for loss in render_view_losses(problem, latents, views, spp, seed, step, loss_fn, view_loss):
        total += loss
    return total


def render_view_losses(problem, latents, views, spp: int, seed: int, step: int, loss_fn,
                       view_loss: ViewLoss | None = None) -> list:
    """Each view's share of the step's mean loss (Dr.Jit scalars, not read back: its own loss / len(views));
    the mean's gradients land on the latents. The divergence guard compares each view with itself
    (fitting/optimize.py): views' losses differ by orders of magnitude."""
    view_loss = view_loss or ViewLoss(problem, loss_fn, spp, frozen=False)
    inputs = {key: latents.latent(key) for key in latents.fitted}
    widths = {fp.key: fp.shape_at(latents.levels[fp.key])[1] for fp in problem.fitted if fp.kind == "map"}
    weight = dr.opaque(mi.Float, 1.0 / len(views))
    shares, grads = [], None
    for v in views:
        loss, g = view_loss.function(problem.scene, inputs, widths, problem.target_tensors[v], problem.sensors[v],
                                     dr.opaque(mi.UInt32, step_seeds(seed, step, v)), weight)
        shares.append(loss)
        grads = g if grads is None else {key: grads[key] + g[key] for key in g}
        for key in inputs:  # the next view starts from no gradient (its own is added above)
            dr.clear_grad(inputs[key])
    for key, g in (grads or {}).items():
        dr.set_grad(inputs[key], g)
    return shares


__all__ = ["step_seeds", "step_views", "render_loss", "render_view_losses", "ViewLoss"]
