"""One environment resolver (``scenes.environments``) for the presets, ``pbrfit render`` and the fitter."""
import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

from scenes.environments import SKIES, environment, model_in_skybox
from scenes.errors import AssetError
from scenes.images import write_image
from scenes.procedural import procedural_environment, sky_cube_faces


def bitmap_array(value) -> np.ndarray:
    return np.array(value, dtype=np.float32)


def test_sky_names_are_distinct_and_each_is_one_sky():
    assert set(SKIES) == {"sky", "cube_sky"}
    sky = environment("sky")
    assert sky["type"] == "envmap"
    np.testing.assert_array_equal(bitmap_array(sky["bitmap"]), procedural_environment())
    cube = environment("cube_sky")
    assert cube["type"] == "cubemap"
    faces = sky_cube_faces(128)
    for key in ("px", "nx", "py", "ny", "pz", "nz"):
        np.testing.assert_array_equal(bitmap_array(cube[key]), faces[key])
    assert environment(None)["type"] == "cubemap" and environment(None, default="sky")["type"] == "envmap"


def test_fit_configs_sky_is_unchanged():
    """``environment = "sky"`` in a fit config: the very map fitting.views made before (fit results stay)."""
    from fitting.views import environment_dict, procedural_environment as fitting_sky

    class Config:
        class scene:
            environment_scale = 2.0

        source = "fit.toml"

    emitter = environment_dict("sky", Config)
    assert emitter["type"] == "envmap" and emitter["scale"] == 2.0
    image = bitmap_array(emitter["bitmap"])
    assert image.shape == (128, 256, 3)
    np.testing.assert_array_equal(image, fitting_sky())
    # Figures of the map as fitting/views.py computed it before it moved to scenes/procedural.py.
    assert float(image.astype(np.float64).sum()) == pytest.approx(54406.82839941606, rel=1e-9)
    np.testing.assert_allclose(image[10, 20], [0.27174463868141174, 0.4167911112308502, 0.9035816788673401], rtol=1e-6)
    np.testing.assert_allclose(image[64, 100], [0.39590969681739807, 0.3465232849121094, 0.2971368730068207], rtol=1e-6)


def test_files_and_folders(tmp_path):
    wide = tmp_path / "pano.exr"
    write_image(wide, np.full((4, 8, 3), 0.25, np.float32))
    pano = environment(wide, scale=3.0)
    assert pano["type"] == "envmap" and pano["scale"] == 3.0
    np.testing.assert_allclose(bitmap_array(pano["bitmap"]), 0.25)
    square = tmp_path / "parrot.exr"
    write_image(square, np.full((4, 4, 3), 0.5, np.float32))
    six = environment(square)
    assert six["type"] == "cubemap" and all(k in six for k in ("px", "nx", "py", "ny", "pz", "nz"))
    folder = tmp_path / "cube"
    folder.mkdir()
    for key in ("px", "nx", "py", "ny", "pz", "nz"):
        write_image(folder / f"{key}.png", np.full((2, 2, 3), 0.5, np.float32))
    assert environment(folder) == {"type": "cubemap", "folder": str(folder), "scale": 1.0}
    assert mi.load_dict({"type": "scene", "sky": environment(folder)}) is not None


def test_missing_path_and_incomplete_folder_name_the_path(tmp_path):
    with pytest.raises(AssetError, match=r"nowhere: no such environment: give a sky name \(sky, cube_sky\)"):
        environment(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(AssetError, match=r"empty: cube map is missing face px"):
        environment(tmp_path / "empty")  # found from the names, before any scene is loaded


def test_presets_and_fitter_share_the_rules(tmp_path):
    """The same folder mistake, given to a preset and to a fit config, is reported the same way."""
    import scenes
    from fitting.config import ConfigError
    from fitting.views import environment_dict

    (tmp_path / "faces").mkdir()
    with pytest.raises(AssetError, match="faces: cube map is missing face px"):
        scenes.preset("skybox", skybox=str(tmp_path / "faces"))

    class Config:
        class scene:
            environment_scale = 1.0

        source = "fit.toml"

        @staticmethod
        def resolve_path(value):
            return tmp_path / value

    with pytest.raises(ConfigError, match="fit.toml: scene.environment: .*faces: cube map is missing face px"):
        environment_dict("faces", Config)


def test_model_in_skybox(shared_asset):
    duck = shared_asset("models", "Duck", "Duck.glb")
    scene = model_in_skybox(duck, None, size=(8, 8), spp=1, normalize=True, auto_camera=True)
    assert scene["environment"]["type"] == "cubemap"  # the cube sky by default, not the model's white sky
    image = np.array(mi.render(mi.load_dict(scene), spp=1))
    assert image.shape[:2] == (8, 8) and np.isfinite(image).all() and image.mean() > 0
