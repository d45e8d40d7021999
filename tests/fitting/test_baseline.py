"""The tutorial loop (fitting/baseline.py): it starts where pbrfit starts, so that the two are compared fairly."""
import numpy as np

import materials  # noqa: F401

from fitting.baseline import baseline_fit
from fitting.problem import Problem

from fit_fixtures import make_config, sphere_scene, stripes


def test_the_tutorial_loop_starts_at_fit_init_where_given_and_at_half_otherwise():
    """``fit.init`` {roughness: 0.2} starts the loop's map there (its first recorded error is that of 0.2
    everywhere); without it, the loop's own 0.5."""
    config = make_config(sphere_scene(stripes()), ["roughness"], res=16, views=2, init={"roughness": 0.2})
    result = baseline_fit(config, seconds=0.1, resolution=8, spp=2, max_steps=1)
    problem = Problem.build(config)
    fp = problem.fitted[0]
    expected = problem.map_errors({fp.key: np.full((8, 8, 1), 0.2)})
    assert abs(result["history"][0]["map_error"]["roughness"] - expected["roughness"]) < 1e-6
    plain = baseline_fit(make_config(sphere_scene(stripes()), ["roughness"], res=16, views=2), seconds=0.1,
                         resolution=8, spp=2, max_steps=1)
    half = problem.map_errors({fp.key: np.full((8, 8, 1), 0.5)})
    assert abs(plain["history"][0]["map_error"]["roughness"] - half["roughness"]) < 1e-6
    assert abs(expected["roughness"] - half["roughness"]) > 0.05, "the two starts must be told apart"
