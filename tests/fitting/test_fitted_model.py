"""A fit of a glTF model ends with ``fitted.glb``: reloaded strictly, it renders the fit's views like the fit."""
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scenes"))
from gltf_fixtures import png_bytes, quad, write_gltf  # noqa: E402

from fitting import config_from_dict, fit  # noqa: E402
from scenes import load_gltf  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:has_property:DeprecationWarning")


def _strict_load(path, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*has_property.*")
        return load_gltf(path, **options)


def _textured_quad(folder) -> Path:
    """A quad whose roughness (G) and metallic (B) come from one 8 x 8 texture: stripes of both."""
    doc, blob = quad()
    doc["meshes"][0]["primitives"][0]["material"] = 0
    orm = np.zeros((8, 8, 3), np.uint8)
    orm[..., 0] = 255
    orm[..., 1] = np.where(np.arange(8)[None, :] < 4, 60, 200)
    orm[..., 2] = np.where(np.arange(8)[:, None] < 4, 0, 255)
    doc["images"] = [{"uri": "orm.png"}]
    doc["textures"] = [{"source": 0}]
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.6, 0.4, 1.0],
                                                  "metallicRoughnessTexture": {"index": 0}}}]
    folder.mkdir(parents=True, exist_ok=True)
    return write_gltf(folder, doc, blob, files={"orm.png": png_bytes(orm)})


def _fit_and_compare(model: Path, out: Path, params, options=None, spp=64):
    config = config_from_dict({
        "scene": {"gltf": str(model), "options": options or {}, "environment": "sky", "max_depth": 2},
        "target": {"views": 3, "held_out": 0, "resolution": 24, "spp": 32, "elevation": [20, 50]},
        "fit": {"params": params, "iterations": 6, "spp": 2, "progress": False, "start_resolution": 4,
                "max_resolution": 8}})
    result = fit(config, out)
    assert result.status == "completed"
    assert result.report["fitted_model"] == {"file": "fitted.glb"}
    glb = out / "fitted.glb"
    # The reload, under the fit's own lights and cameras: the fit's scene with its cameras swapped for the views.
    from fitting.problem import Problem
    from fitting.views import build_scene_dict

    problem = Problem.build(config)
    answers = {fp.key: result.maps[fp.name] for fp in problem.fitted}
    problem.put_physical(answers)
    reloaded_config = config_from_dict({**{"scene": {"gltf": str(glb), "options": options or {},
                                                     "environment": "sky", "max_depth": 2}},
                                        "target": {"views": 3, "held_out": 0, "resolution": 24, "spp": 32,
                                                   "elevation": [20, 50]},
                                        "fit": {"params": params, "progress": False}})
    _strict_load(glb, **(options or {}))  # the loader's strict validation, every warning an error
    reloaded = mi.load_dict(build_scene_dict(reloaded_config))
    for i, sensor in enumerate(problem.sensors):
        fitted_img = problem.render(sensor, spp, 100 + i)
        again = problem.render(sensor, spp, 200 + i)  # the same scene at another seed: the render noise
        reload_img = np.asarray(mi.render(reloaded, sensor=sensor, spp=spp, seed=100 + i).numpy())
        noise = np.abs(fitted_img - again).mean()
        assert fitted_img.mean() > 0.01, "the view sees the model"
        difference = np.abs(fitted_img - reload_img).mean()
        assert difference < max(1.5 * noise, 2e-3), (i, difference, noise)
    return result


def test_a_procedural_models_fit_is_carried_out_as_glb(tmp_path):
    model = _textured_quad(tmp_path / "model")
    _fit_and_compare(model, tmp_path / "out", ["roughness", "metallic"])


def test_water_bottles_fit_is_carried_out_as_glb(tmp_path, shared_asset):
    model = shared_asset("models", "WaterBottle", "WaterBottle.gltf")
    _fit_and_compare(model, tmp_path / "out", ["roughness", "metallic"], options={"normalize": True})
