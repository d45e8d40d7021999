"""Forward-mode renders (fitting/forward.py): the tangent image, and Dr.Jit's refusal met by each caller."""
import gc

import numpy as np
import pytest

import drjit as dr
import materials  # noqa: F401
import mitsuba as mi

from fitting.forward import ForwardModeRefused, tangent_image
from fitting.uncertainty import texel_uncertainty

from fit_fixtures import colour_problem, holding_gradients


def test_the_tangent_image_is_the_renders_derivative():
    """Every texel of the base colour grown by one: the image's mean derivative matches a central difference of
    two renders at the same seed (to 5 %: the lobe choice depends on the colour, so a fixed seed is not exactly
    linear in it)."""
    problem, starts = colour_problem()
    key = problem.fitted[0].key
    sensor = problem.sensors[0]
    leaves = problem.put_physical(starts, track=[key])
    tangent = tangent_image(problem, [(leaves[key], dr.full(mi.TensorXf, 1.0, leaves[key].shape))], sensor, 64, 11)
    step = 0.1
    means = []
    for sign in (1, -1):
        problem.put_physical({key: np.asarray(starts[key]) + sign * step})
        means.append(float(np.mean(problem.render(sensor, 64, 11))))
    difference = (means[0] - means[1]) / (2 * step)
    assert difference > 0.01, "the base colour must brighten the sphere's pixels"
    assert abs(float(np.mean(tangent)) - difference) <= 0.05 * difference, (float(np.mean(tangent)), difference)


def test_a_refused_forward_render_names_its_cause_and_the_uncertainty_falls_back_to_its_probes():
    """With another scene holding gradient-tracking values, the tangent render raises ``ForwardModeRefused``;
    the uncertainty then takes each parameter's whole-move curvature from its random probes, says so in its
    notes, and its constant's sigma is near the exact directions' (once that scene is gone)."""
    other = holding_gradients()
    problem, starts = colour_problem()
    key = problem.fitted[0].key
    leaves = problem.put_physical(starts, track=[key])
    with pytest.raises(ForwardModeRefused, match="another scene in this process"):
        tangent_image(problem, [(leaves[key], dr.full(mi.TensorXf, 1.0, leaves[key].shape))],
                      problem.sensors[0], 8, 1)
    answers = {key: np.asarray(starts[key])}
    fallback = texel_uncertainty(problem, answers, probes=8, spp=8, seed=1)
    assert fallback.notes and "random probes" in fallback.notes[0] and "refused" in fallback.notes[0]
    assert all(np.all(np.isfinite(s)) for s in fallback.sigma.values())
    del other
    gc.collect()
    problem, starts = colour_problem()
    exact = texel_uncertainty(problem, {key: np.asarray(starts[key])}, probes=8, spp=8, seed=1)
    assert not exact.notes
    ratio = np.asarray(fallback.constant_information[key]) / np.asarray(exact.constant_information[key])
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
