"""cameras.json and its images: every mistake is one AssetError line naming the file (and the view).

Before these checks, an all-NaN matrix, a NaN origin, an origin equal to its target, a singular
matrix, ``"held_out": 5`` and ``"fov": 0`` or ``"wide"`` either completed a fit with exit 0 or
leaked a traceback.
"""
import json

import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

from fitting import config_from_dict
from fitting.cli import run_fit_command
from fitting.views import load_targets
from scenes import AssetError
from scenes.images import write_image

RES = 8


def write_exr(path, image):
    """An EXR as any tool may write it, NaN included (scenes.images.write_image refuses NaN)."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(image, np.float32)}) as exr:
        exr.write(str(path))


def look_at_matrix(origin, target=(0, 0, 0), up=(0, 1, 0)):
    return np.asarray(mi.ScalarTransform4f().look_at(origin=list(origin), target=list(target),
                                                      up=list(up)).matrix).tolist()


def good_cameras():
    return {"fov": 35,
            "views": [{"image": "v0.exr", "to_world": look_at_matrix([0, 1, 4])},
                      {"image": "v1.exr", "origin": [4, 1, 0], "target": [0, 0, 0], "up": [0, 1, 0]},
                      {"image": "v2.exr", "origin": [0, 1, -4], "target": [0, 0, 0], "fov": 30}],
            "held_out": ["v2.exr"]}


@pytest.fixture
def photos(tmp_path):
    """A folder of tiny EXR targets; ``photos(cameras)`` writes its cameras.json and returns the config."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(3):
        write_image(folder / f"v{i}.exr", np.full((RES, RES, 3), 0.1 * (i + 1), np.float32))

    def make(cameras, raw=None):
        path = folder / "cameras.json"
        if raw is not None:
            path.write_bytes(raw)
        else:
            path.write_text(json.dumps(cameras))  # NaN and Infinity come out as JSON's non-standard literals
        return config_from_dict({"scene": {"scene_dict": {"ball": {"type": "sphere"}}},
                                 "target": {"synthetic": False, "images": str(folder)},
                                 "fit": {"params": ["reflectance"]}}), path

    make.folder = folder
    return make


def test_a_good_cameras_file_gives_fitted_and_held_out_views(photos):
    config, _ = photos(good_cameras())
    sensors, images, held_sensors, held_images = load_targets(config)
    assert len(sensors) == 2 and len(held_sensors) == 1
    assert all(img.shape == (RES, RES, 3) for img in images + held_images)
    origin = np.asarray(sensors[1].world_transform().translation()).ravel()
    np.testing.assert_allclose(origin, [4, 1, 0], atol=1e-5)
    assert mi.traverse(held_sensors[0])["x_fov"][0] == pytest.approx(30, abs=1e-3), \
        "a view's own fov wins over the file's"


def set_view(field, value, view=0):
    cameras = good_cameras()
    cameras["views"][view][field] = value
    if field in ("origin", "target", "up"):
        cameras["views"][view].pop("to_world", None)
        cameras["views"][view].setdefault("origin", [0, 1, 4])
        cameras["views"][view].setdefault("target", [0, 0, 0])
    return cameras


def with_top(field, value):
    cameras = good_cameras()
    cameras[field] = value
    return cameras


NAN = float("nan")
SINGULAR = [[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]
SCALED = (np.asarray(look_at_matrix([0, 1, 4])) @ np.diag([2, 2, 2, 1])).tolist()

BAD_CAMERAS = [
    ("all-NaN matrix", set_view("to_world", [[NAN] * 4] * 4), r"views\[0\] \"to_world\" has a non-finite entry"),
    ("NaN origin", set_view("origin", [NAN, 1, 4]), r"views\[0\] \"origin\" must be three finite numbers"),
    ("infinite target", set_view("target", [0, float("inf"), 0]), r"views\[0\] \"target\" must be three finite"),
    ("origin is target", set_view("origin", [0, 0, 0]), r"views\[0\] \"origin\" and \"target\" are the same point"),
    ("zero up", set_view("up", [0, 0, 0], view=1), r"views\[1\] \"up\" is the zero vector"),
    ("singular matrix", set_view("to_world", SINGULAR), r"views\[0\] \"to_world\" is singular"),
    ("scaled matrix", set_view("to_world", SCALED), r"views\[0\] \"to_world\" scales or shears"),
    ("projective matrix", set_view("to_world", look_at_matrix([0, 1, 4])[:3] + [[0, 0, 1, 1]]),
     r"views\[0\] \"to_world\" must be affine"),
    ("3x3 matrix", set_view("to_world", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), r"views\[0\] \"to_world\" must be a 4x4"),
    ("matrix of text", set_view("to_world", [["a"] * 4] * 4), r"views\[0\] \"to_world\" must be a 4x4"),
    ("matrix and origin", {"views": [{"image": "v0.exr", "to_world": look_at_matrix([0, 1, 4]),
                                      "origin": [0, 1, 4]}]}, r"views\[0\] gives both \"to_world\" and \"origin\""),
    ("no camera", {"views": [{"image": "v0.exr"}]}, r"views\[0\] needs \"to_world\" or \"origin\" and \"target\""),
    ("origin of text", set_view("origin", "here"), r"views\[0\] \"origin\" must be three finite numbers"),
    ("origin of booleans", set_view("origin", [True, False, True]), r"views\[0\] \"origin\" must be three finite"),
    ("fov 0 in the file", with_top("fov", 0), r"\"fov\" must be a number of degrees in \[1, 170\], got 0"),
    ("fov wide in a view", set_view("fov", "wide", view=1), r"views\[1\] \"fov\" must be a number of degrees"),
    ("fov NaN", set_view("fov", NAN, view=2), r"views\[2\] \"fov\" must be a number of degrees .*got nan"),
    ("fov true", set_view("fov", True, view=2), r"views\[2\] \"fov\" must be a number of degrees .*got true"),
    ("held_out 5", with_top("held_out", 5), r"\"held_out\" must be a list of image names, got 5"),
    ("held_out unknown", with_top("held_out", ["v9.exr"]), r"\"held_out\" names 'v9.exr', which no view has"),
    ("everything held out", with_top("held_out", ["v0.exr", "v1.exr", "v2.exr"]), r"every view is held out"),
    ("unknown view key", set_view("orign", [0, 1, 4], view=1), r"views\[1\] has no key 'orign' \(did you mean"),
    ("unknown file key", with_top("view", []), r"has no key 'view' \(did you mean 'views'\?\)"),
    ("no views", with_top("views", []), r"needs a non-empty list \"views\""),
    ("views not a list", with_top("views", {"image": "v0.exr"}), r"needs a non-empty list \"views\""),
    ("view not an object", with_top("views", ["v0.exr"]), r"views\[0\] must be an object"),
    ("image not a string", set_view("image", 3), r"views\[0\] has no \"image\""),
    ("too many views", with_top("views", good_cameras()["views"][1:2] * 300), r"has 300 views, more than 256"),
]


@pytest.mark.parametrize("name,cameras,message", BAD_CAMERAS, ids=[c[0] for c in BAD_CAMERAS])
def test_a_bad_camera_is_one_line_naming_the_file_and_the_view(photos, name, cameras, message):
    config, path = photos(cameras)
    with pytest.raises(AssetError, match=message) as info:
        load_targets(config)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


@pytest.mark.parametrize("raw,message", [(b"{\"views\": [", r"invalid JSON"), (b"\xff\xfe\x00garbage", r"not UTF-8"),
                                         (b"[1, 2, 3]", r"must hold a JSON object"), (b"\"views\"", r"JSON object"),
                                         (b"", r"invalid JSON")])
def test_a_file_that_is_not_a_cameras_object_is_one_line(photos, raw, message):
    config, path = photos(None, raw=raw)
    with pytest.raises(AssetError, match=message) as info:
        load_targets(config)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_a_missing_image_or_folder_is_named(photos):
    config, _ = photos(good_cameras())
    (photos.folder / "v1.exr").unlink()
    with pytest.raises(AssetError, match=r"v1.exr: no such image file"):
        load_targets(config)
    config.target.images = str(photos.folder / "absent")
    with pytest.raises(AssetError, match=r"absent: no such folder"):
        load_targets(config)


def test_an_image_with_non_finite_pixels_is_refused(photos):
    config, _ = photos(good_cameras())
    image = np.full((RES, RES, 3), 0.5, np.float32)
    image[2, 3, 1] = np.nan
    image[4, 4, 0] = np.inf
    write_exr(photos.folder / "v1.exr", image)
    with pytest.raises(AssetError, match=r"v1.exr: has 2 non-finite values"):
        load_targets(config)


def test_a_grey_image_becomes_three_equal_channels(photos):
    config, _ = photos(good_cameras())
    write_image(photos.folder / "v0.exr", np.full((RES, RES, 1), 0.25, np.float32))
    sensors, images, _, _ = load_targets(config)
    assert images[0].shape == (RES, RES, 3) and np.allclose(images[0], 0.25)


def test_the_command_prints_the_camera_mistake_in_one_line(photos, tmp_path, capsys):
    _, path = photos(set_view("origin", [0, 0, 0]))
    config = tmp_path / "fit.toml"
    config.write_text(f"[scene]\npreset = \"pbr_spheres\"\n[target]\nsynthetic = false\n"
                      f"images = \"{photos.folder}\"\n[fit]\nparams = [\"metallic\"]\nprogress = false\n")
    code = run_fit_command(config, tmp_path / "out")
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "Traceback" not in err, err
    assert err.startswith(f"pbrfit: error: {path}: views[0] \"origin\" and \"target\" are the same point"), err


def test_the_checks_accept_what_other_tools_export():
    """A float32 round trip of a look-at matrix (as exporters write it) and a mirrored camera are cameras."""
    from fitting.views import look_at_problem, to_world_problem

    m = np.asarray(look_at_matrix([1.3, 2.1, -3.7], [0.2, 0.1, 0], [0, 1, 0]), np.float32).astype(float)
    assert to_world_problem(m.tolist()) is None
    assert to_world_problem((m @ np.diag([-1, 1, 1, 1])).tolist()) is None
    assert look_at_problem([0, 5, 0], [0, 0, 0], [0, 1, 0]) is None, "up along the view is made orthogonal later"
