"""The course's presets: each builds, loads and renders; orientation and light calibration are right."""
import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

import scenes
from fitting.render import render
from scenes.meshes import quad
from scenes.presets.common import camera, course_point_light

TINY = dict(size=(24, 24), spp=2)


@pytest.mark.parametrize("name", scenes.preset_names())
def test_every_preset_renders_finite_and_not_black(name):
    image = render(scenes.preset(name, **TINY), progress=False)
    assert image.shape == (24, 24, 3)
    assert np.all(np.isfinite(image)) and image.mean() > 1e-3, f"{name}: mean {image.mean()}"


def test_required_presets_exist():
    required = {"textured_quad", "bump", "normal_map", "skybox", "mirror", "phong", "phong_albedo",
                "phong_metalness", "phong_roughness", "phong_ao", "emission", "pbr_spheres"}
    assert required <= set(scenes.preset_names())


def test_unknown_preset_and_option_are_clear():
    with pytest.raises(ValueError, match="unknown preset 'nope'; choose one of: .*textured_quad"):
        scenes.preset("nope")
    with pytest.raises(ValueError, match="preset 'skybox' takes no option 'height'"):
        scenes.preset("skybox", height="x.png")
    with pytest.raises(ValueError, match="size: must be between"):
        scenes.preset("skybox", size=(0, 10))


def test_textured_quad_shows_the_image_upright():
    """Unlit quad: the image's top-left quadrant must appear at the top-left of the picture."""
    colours = np.array([[[1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 1, 0]]], np.float32)  # TL red, TR green, BL blue
    texture = np.repeat(np.repeat(colours, 8, axis=0), 8, axis=1)
    image = render(scenes.preset("textured_quad", texture=texture, size=(64, 64), spp=4), progress=False)
    # The quad spans about the central 86 % of the frame; sample well inside each quadrant.
    for (row, col), expected in {(20, 20): colours[0, 0], (20, 44): colours[0, 1], (44, 20): colours[1, 0],
                                 (44, 44): colours[1, 1]}.items():
        np.testing.assert_allclose(image[row, col], expected, atol=1e-4, err_msg=f"pixel {(row, col)}")


def test_course_light_gives_the_course_colour_on_a_facing_white_surface():
    """colour = albedo × light colour × cos θ, as the course's shader, at the object's centre."""
    scene = {"type": "scene", "integrator": {"type": "direct"},
             "sensor": camera(origin=(0, 0, 3), fov=10, size=(8, 8), spp=1),
             "quad": quad(bsdf={"type": "diffuse", "reflectance": {"type": "rgb", "value": [1, 1, 1]}}),
             "light": course_point_light(position=(0, 0, 2), color=(0.5, 0.5, 0.5))}
    image = render(scene, progress=False)
    # The view covers |x|, |y| < 0.27: cos θ / d² varies by under 2 % there.
    np.testing.assert_allclose(image[3:5, 3:5], 0.5, rtol=0.01)


def test_preset_dicts_load_twice():
    scene = scenes.preset("bump", **TINY)
    mi.load_dict(scene)
    mi.load_dict(scene)


def test_missing_asset_is_an_asset_error(tmp_path):
    with pytest.raises(scenes.AssetError, match="missing.png: no such image file"):
        scenes.preset("bump", height=str(tmp_path / "missing.png"))
    with pytest.raises(scenes.AssetError, match="nothere: no such environment"):
        scenes.preset("skybox", skybox=str(tmp_path / "nothere"))


def test_real_assets_are_accepted(shared_asset):
    scene = scenes.preset("bump", height=str(shared_asset("tp", "bumpmap.png")), **TINY)
    assert np.isfinite(render(scene, progress=False)).all()
    scene = scenes.preset("skybox", skybox=str(shared_asset("skybox_lake")), **TINY)
    assert render(scene, progress=False).mean() > 0.01


def test_mirror_takes_a_gltf_mesh_placed_and_mirror_finished(shared_asset):
    scene = scenes.preset("mirror", mesh=str(shared_asset("models", "Duck", "Duck.glb")), **TINY)
    shapes = {k: v for k, v in scene.items() if k.startswith("mesh_")}
    assert shapes, "the duck's shapes are in the scene"
    loaded = mi.load_dict(scene)
    duck = [s for s in loaded.shapes() if s.id().startswith("mesh_")]
    box = duck[0].bbox()
    # Normalised to a unit box, scaled by 0.9 and moved to x = 0.75.
    assert max(box.max - box.min) == pytest.approx(0.9, rel=1e-3)
    assert (box.min.x + box.max.x) / 2 == pytest.approx(0.75, abs=1e-3)
    assert all("Conductor" in str(s.bsdf()) or "conductor" in str(s.bsdf()).lower() for s in duck)
    assert np.isfinite(render(scene, progress=False)).all()


def test_mirror_rejects_unknown_mesh_formats(tmp_path):
    bad = tmp_path / "shape.stl"
    bad.write_text("solid")
    with pytest.raises(scenes.AssetError, match="unsupported mesh format '.stl'"):
        scenes.preset("mirror", mesh=str(bad))


def _plane_centre(height, lighting, scale=4.0):
    """The radiance at the plane's centre: the preset's camera narrowed to one pixel of half a degree."""
    grey = np.full((2, 2, 3), 0.8, np.float32)
    scene = scenes.preset("bump", height=np.asarray(height, np.float32), texture=grey, lighting=lighting,
                          scale=scale)
    # Many samples: a channel is lit only when next-event estimation picks its light (a third of them).
    scene["sensor"] = camera(origin=(0, -1.6, 2.6), target=(0, 0, 0), fov=0.5, size=(1, 1), spp=32768)
    return render(scene, progress=False)[0, 0]


def test_photometric_lighting_gives_each_channel_its_own_light():
    """Three lights at 35 degrees elevation: a flat grey plane shows 0.8 (sin 35 + ambient 0.03) in every
    channel; a relief rising towards +x tilts its normal towards the red light (-x), away from the green."""
    flat = _plane_centre(np.zeros((8, 8)), "photometric")
    np.testing.assert_allclose(flat, 0.8 * (np.sin(np.radians(35)) + 0.03), rtol=0.02)
    ramp = np.tile(np.linspace(0.0, 1.0, 64), (64, 1))  # height rising with u, i.e. towards +x
    tilted = _plane_centre(ramp, "photometric", scale=16.0)
    assert tilted[0] > 1.15 * flat[0] and tilted[1] < 0.85 * flat[1], (flat, tilted)
    assert abs(tilted[2] - flat[2]) < 0.05 * flat[2], (flat, tilted)
    side = _plane_centre(np.zeros((8, 8)), "side")
    assert np.ptp(side) < 0.01 * side.mean(), "the course's side light is white"


def test_unknown_relief_lighting_is_a_clear_error():
    with pytest.raises(ValueError, match="lighting: must be one of side, photometric"):
        scenes.preset("bump", lighting="studio")
