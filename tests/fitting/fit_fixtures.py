"""Tiny fit scenes shared by the fitting tests (a sphere under the procedural sky, 16² views)."""
import numpy as np

from fitting import config_from_dict
from scenes.images import bitmap_texture


def sphere_scene(roughness=0.3, bsdf="principled"):
    """A sphere under the procedural sky; roughness a float (a `.value` parameter) or an (h, w) map."""
    rough = bitmap_texture(np.asarray(roughness, np.float32)[..., None], "linear", 1) \
        if np.ndim(roughness) == 2 else float(roughness)
    if bsdf == "roughconductor":
        material = {"type": "roughconductor", "material": "Au", "alpha": rough}
    else:
        material = {"type": "principled", "base_color": {"type": "rgb", "value": [0.8, 0.6, 0.3]},
                    "metallic": 1.0, "roughness": rough}
    return {"ball": {"type": "sphere", "bsdf": material}}


def colour_sphere_scene(n=8):
    """A dielectric sphere whose base colour is a 3-channel map (two colours side by side): a colour bitmap
    stores a variable derived from the one put into it, which a frozen step must see through."""
    colours = np.empty((n, n, 3), np.float32)
    colours[:, : n // 2] = [0.7, 0.2, 0.1]
    colours[:, n // 2:] = [0.1, 0.3, 0.6]
    material = {"type": "principled", "base_color": bitmap_texture(colours, "linear", 3), "metallic": 0.0,
                "roughness": 0.4}
    return {"ball": {"type": "sphere", "bsdf": material}}


def stripes(n=16):
    m = np.full((n, n), 0.25, np.float32)
    m[:, n // 2:] = 0.6
    return m


def make_config(scene, params, res=16, views=4, iterations=30, **fit_options):
    fit_table = {"params": params, "iterations": iterations, "spp": 2, "views_per_step": 2, "progress": False,
                 "checkpoint_every": 2, "seed": 3}
    fit_table.update(fit_options)
    return config_from_dict({
        "scene": {"scene_dict": scene, "environment": "sky", "max_depth": 2},
        "target": {"views": views, "resolution": res, "spp": 32, "held_out": 1, "elevation": [0, 40]},
        "fit": fit_table})


def map_config(iterations=8, **options):
    """A roughness map on a 4-8 ladder: small, but it changes level, so checkpoints hold two shapes."""
    return make_config(sphere_scene(stripes()), ["roughness"], iterations=iterations, start_resolution=4,
                       max_resolution=8, **options)


def colour_problem():
    """(the built problem of a base-colour map on ``colour_sphere_scene`` at 16², each fitted key's start)."""
    from fitting.problem import Problem

    config = make_config(colour_sphere_scene(), ["base_color"], res=16, views=2, start_resolution=8,
                         max_resolution=8)
    problem = Problem.build(config)
    return problem, {fp.key: problem.start_value(fp) for fp in problem.fitted}


def holding_gradients():
    """Another live scene with a gradient-tracking roughness in its bitmap: what makes Dr.Jit refuse a forward-mode
    render (``fitting.forward.ForwardModeRefused``) while it lives."""
    from fitting.problem import Problem

    other = Problem.build(make_config(sphere_scene(stripes()), ["roughness"], start_resolution=8, max_resolution=8))
    rough = other.fitted[0]
    other.put_physical({rough.key: np.full_like(other.start_value(rough), 0.4)}, track=[rough.key])
    return other
