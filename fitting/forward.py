"""Forward-mode renders: the derivative of a view's image along a direction in the fitted parameters.

The colour start (``J 1``, every colour texel grown by one) and the uncertainty (each parameter moved as a
whole, channel by channel) both need ``dI / dt`` for ``theta + t v``: one forward-mode render per direction,
exact where random adjoint probes are noisy. Both go through ``tangent_image``, so that the order Mitsuba's
forward mode needs (the tangents pushed into the scene's own derived variables *before* the render: a colour
bitmap keeps a copy of the value put into it) and Dr.Jit's refusal are handled in one place.

The refusal: Dr.Jit 1.5 refuses prb's forward-mode render (its ``dr.forward_to`` inside the render loop) while
any other live variable has an untraversed derivative edge. A bitmap's ``parameters_changed`` makes one from a
gradient-tracking value put into it, and it lives as long as that scene. Reproduced with Mitsuba's own plugins
only (scene A: a gradient-tracking roughness put into its bitmap; scene B, built after: the forward-mode render
fails; traversing A's value forward first, or freeing A, lets it run). pbrfit's fits and the tutorial loop put
their answers back without gradients when they end, so that only a scene a caller still holds with such values
causes it; ``ForwardModeRefused`` then names the cause, and each caller falls back to what it can do without.
"""
from __future__ import annotations

import numpy as np

import drjit as dr
import mitsuba as mi

#: The words of Dr.Jit 1.5's refusal (see the module docstring).
REFUSAL = "lies outside of the current dr.isolate_grad() scope"


class ForwardModeRefused(RuntimeError):
    """Dr.Jit refused a forward-mode render because another live scene holds gradient-tracking values."""

    def __init__(self):
        super().__init__("Dr.Jit refused a forward-mode render because another scene in this process still holds "
                         "gradient-tracking values (an earlier fit or loop still referenced)")


def tangent_image(problem, tangents: list, sensor, spp: int, seed: int) -> np.ndarray:
    """The image's derivative (H, W, C) numpy along ``tangents`` [(leaf, tangent)]: each leaf a
    gradient-tracking value already put into the scene (``problem.put`` or ``put_physical(..., track=...)``),
    its tangent a Dr.Jit value of its type. Raises ``ForwardModeRefused`` where Dr.Jit refuses (see above)."""
    for leaf, tangent in tangents:
        dr.set_grad(leaf, tangent)
        dr.enqueue(dr.ADMode.Forward, leaf)
    try:
        # The scene's own derived variables (a colour bitmap keeps a copy) take their tangents before the render.
        dr.traverse(dr.ADMode.Forward, dr.ADFlag.ClearEdges)
        image = mi.render(problem.scene, problem.params, sensor=sensor, spp=spp, seed=seed, seed_grad=seed + 1)
        dr.forward_to(image)
    except RuntimeError as error:
        # Raised inside the render's loop, the words are on the error's cause (``dr.while_loop()`` wraps it).
        if REFUSAL in " ".join(f"{error} {error.__cause__ or ''}".split()):
            raise ForwardModeRefused() from error
        raise
    return np.asarray(dr.grad(image).numpy(), np.float64)


__all__ = ["tangent_image", "ForwardModeRefused", "REFUSAL"]
