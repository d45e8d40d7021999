"""The scene, the cameras and the targets of a fit.

- ``build_scene_dict(config)``: the scene dict from ``[scene]`` (a glTF model,
  a preset, or an in-memory dict), with the environment, lights and the
  differentiable integrator the config asks for.
- ``place_cameras(...)``: views around the object's bounding sphere on a
  Fibonacci spiral (even coverage, no two views alike), split into fitted and
  held-out views.
- ``render_targets`` / ``load_targets``: synthetic targets rendered from the
  scene's own materials, or images on disk with their ``cameras.json``.
- ``uv_observations``: the UV of every pixel centre that lands on the shapes
  carrying a parameter, from which the per-texel coverage is splatted.

``cameras.json`` (for ``images = "folder"``)::

    {"fov": 35,
     "views": [{"image": "view_00.exr", "origin": [0, 1, 4], "target": [0, 0, 0], "up": [0, 1, 0]},
               {"image": "view_01.png", "to_world": [[...4x4 row-major...]], "fov": 30}],
     "held_out": ["view_01.png"]}

``read_cameras`` checks the whole file before any image is read (unknown keys, NaN, a camera whose
origin is its target, a singular or scaled matrix, a field of view outside [1, 170] degrees, a
held-out name no view has): each problem is one ``AssetError`` line naming the file and the view.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

import mitsuba as mi
import drjit as dr

from .config import (MAX_RESOLUTION, MAX_TARGET_PIXELS, MAX_VIEWS, ConfigError, is_finite, is_number,
                     number_vector, show, suggest)


# ---------------------------------------------------------------- environment
def procedural_environment(width: int = 256) -> np.ndarray:
    """The structured sky of ``environment = "sky"``; it lives in ``scenes.procedural``."""
    from scenes.procedural import procedural_environment as sky

    return sky(width)


def environment_dict(value, config) -> dict:
    """An emitter dict for ``scene.environment``, by ``scenes.environments.environment``'s rules:
    ``"sky"`` (or another of its sky names), an image file, or a cube-map folder beside the config."""
    from scenes.environments import SKIES, environment
    from scenes.errors import AssetError

    source = value if value in SKIES else config.resolve_path(value)
    try:
        return environment(source, float(config.scene.environment_scale))
    except AssetError as error:
        raise ConfigError(f"scene.environment: {error}", config.source) from None


def _resolve_options(config, options: dict) -> dict:
    """Option strings naming files beside the config (e.g. ``height = "bumpmap.png"``) become full paths."""
    out = {}
    for key, value in options.items():
        if isinstance(value, str) and not Path(value).is_absolute() and config.resolve_path(value).exists():
            value = str(config.resolve_path(value))
        out[key] = value
    return out


def build_scene_dict(config) -> dict:
    """The Mitsuba scene dict for ``config.scene`` (sensors are added separately)."""
    s = config.scene
    options = _resolve_options(config, s.options)
    if s.scene_dict is not None:
        # A callable builds a fresh dict (and fresh mesh objects) for every fit.
        scene = dict(s.scene_dict() if callable(s.scene_dict) else s.scene_dict)
    elif s.gltf:
        import scenes

        loader = getattr(scenes, "load_gltf", None)
        if loader is None:
            raise ConfigError("scene.gltf: this installation has no glTF loader (scenes.load_gltf)", config.source)
        path = config.resolve_path(s.gltf)
        if not path.exists():
            raise ConfigError(f"scene.gltf: no such file: {path}", config.source)
        scene = dict(loader(path, **options))
    else:
        import scenes

        make = getattr(scenes, "preset", None)
        if make is None:
            raise ConfigError("scene.preset: this installation has no presets (scenes.preset)", config.source)
        try:
            scene = dict(make(s.preset, **options))
        except ValueError as error:  # unknown preset or option: the preset's own clear message
            raise ConfigError(f"scene.preset: {error}", config.source) from None
    scene.setdefault("type", "scene")
    # Our cameras replace the scene's own (targets and fit must share them).
    for key in [k for k, v in scene.items() if isinstance(v, dict) and
                v.get("type") in ("perspective", "orthographic", "thinlens")]:
        del scene[key]
    if s.environment is not None:
        for key in [k for k, v in scene.items() if isinstance(v, dict) and
                    v.get("type") in ("envmap", "constant", "cubemap", "sky", "sunsky")]:
            del scene[key]
        scene["fit_environment"] = environment_dict(s.environment, config)
    for i, light in enumerate(s.lights):
        light = dict(light)
        for name in ("intensity", "irradiance", "radiance"):
            if isinstance(light.get(name), (int, float, list)):
                value = light[name]
                light[name] = {"type": "rgb", "value": value if isinstance(value, list) else [float(value)] * 3}
        if "position" in light and isinstance(light["position"], list):
            light["position"] = [float(x) for x in light["position"]]
        scene[f"fit_light_{i}"] = light
    scene["integrator"] = {"type": s.integrator, "max_depth": int(s.max_depth)}
    return scene


def load_scene(config):
    """The fit's scene. A plugin's ``AssetError`` (a bad texture, a missing cube face) stays one, naming its
    file; anything else Mitsuba refuses becomes a ``ConfigError`` naming the config."""
    from scenes.errors import AssetError

    from .render import load_scene as load_scene_dict

    scene_dict = build_scene_dict(config)
    try:
        return load_scene_dict(scene_dict)
    except AssetError:
        raise
    except Exception as error:  # Mitsuba's own message, one line
        first = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
        raise ConfigError(f"[scene]: Mitsuba could not load the scene: {first}", config.source) from None


# ---------------------------------------------------------------- cameras
def shapes_for_key(scene, key: str) -> list:
    """Shapes whose id, or whose BSDF's id, starts the parameter ``key`` (all shapes if none match)."""
    prefix = key.split(".")[0]
    found = []
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        if shape.id() == prefix or (bsdf is not None and bsdf.id() == prefix):
            found.append(shape)
    return found or list(scene.shapes())


def bounding_sphere(shapes) -> tuple[np.ndarray, float]:
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for shape in shapes:
        box = shape.bbox()
        lo = np.minimum(lo, np.array(box.min, np.float64))
        hi = np.maximum(hi, np.array(box.max, np.float64))
    if not np.all(np.isfinite(lo)):
        return np.zeros(3), 1.0
    centre = (lo + hi) / 2
    # Between the half largest extent (a sphere, seen from any side) and the half diagonal (a box's corner):
    # the half diagonal frames a round object at a third of the picture.
    extent = hi - lo
    radius = 0.5 * max(float(extent.max()) * 1.1, float(np.linalg.norm(extent)) * 0.7)
    return centre, max(radius, 1e-3)


def _basis(up):
    up = np.asarray(up, np.float64)
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 0, 1.0])
    a = np.cross(up, helper)
    a /= np.linalg.norm(a)
    b = np.cross(a, up)
    return up, a, b


def view_directions(count: int, placement: str, up, elevation) -> np.ndarray:
    """``count`` unit directions from the object towards the cameras."""
    up, a, b = _basis(up)
    lo, hi = (math.radians(e) for e in elevation)
    golden = math.pi * (3 - math.sqrt(5))
    dirs = []
    for i in range(count):
        if placement == "ring":
            el = (lo + hi) / 2
            az = 2 * math.pi * i / count
        else:
            # Uniform in sin(elevation) between the bounds: equal area per view.
            t = (i + 0.5) / count
            s0, s1 = math.sin(lo), math.sin(hi)
            el = math.asin(s0 + (s1 - s0) * t)
            az = golden * i
        dirs.append(math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up)
    return np.array(dirs)


def make_sensor(origin, target, up, fov, width, height, spp=1, to_world=None):
    if to_world is None:
        up = np.asarray(up, np.float64)
        fwd = np.asarray(target, np.float64) - np.asarray(origin, np.float64)
        if abs(np.dot(fwd / np.linalg.norm(fwd), up / np.linalg.norm(up))) > 0.999:
            up = _basis(fwd)[1]
        to_world = mi.ScalarTransform4f().look_at(origin=[float(x) for x in origin],
                                                  target=[float(x) for x in target], up=[float(x) for x in up])
    return mi.load_dict({"type": "perspective", "fov": float(fov), "to_world": to_world,
                         "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                                  "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                         "sampler": {"type": "independent", "sample_count": int(spp)}})


def place_cameras(scene, keys, target_config) -> tuple[list, list]:
    """Fitted and held-out sensors around the shapes that carry ``keys``."""
    t = target_config
    shapes = []
    for key in keys:
        shapes += [s for s in shapes_for_key(scene, key) if s not in shapes]
    centre, radius = bounding_sphere(shapes)
    distance = radius * (t.distance if t.distance else 1.08 / math.sin(math.radians(t.fov) / 2))
    total = t.views + t.held_out
    dirs = view_directions(total, t.placement, t.up, t.elevation)
    held = set(np.linspace(0, total - 1, t.held_out + 2)[1:-1].round().astype(int).tolist()) if t.held_out else set()
    width, height = t.resolution
    fitted, held_out = [], []
    for i, d in enumerate(dirs):
        sensor = make_sensor(centre + distance * d, centre, t.up, t.fov, width, height)
        (held_out if i in held else fitted).append(sensor)
    return fitted, held_out


# ---------------------------------------------------------------- targets
def render_targets(scene, sensors, spp: int, seed: int = 0) -> list[np.ndarray]:
    """High-spp renders of ``sensors`` with the scene as it is (the truth)."""
    images = []
    for i, sensor in enumerate(sensors):
        image = mi.render(scene, sensor=sensor, spp=spp, seed=seed * 7919 + 104729 + i)
        images.append(np.asarray(image.numpy(), np.float32))
    return images


# ---------------------------------------------------------------- cameras.json
#: The keys of a cameras.json, and of each of its views.
CAMERAS_KEYS = ("fov", "views", "held_out")
VIEW_KEYS = ("image", "origin", "target", "up", "to_world", "fov")
#: How far a to_world's rotation part may be from orthonormal: Mitsuba's perspective camera refuses
#: any scale (measured: a column 1.0005 long is refused), and a float32 round trip of a rotation stays
#: far inside it (tests/fitting/test_cameras.py).
ORTHONORMAL_TOLERANCE = 1e-4


def fov_problem(value) -> str | None:
    """What is wrong with a field of view in degrees (None: nothing)."""
    if not is_finite(value) or not 1 <= value <= 170:
        return f"\"fov\" must be a number of degrees in [1, 170], got {show(value)}"
    return None


def look_at_problem(origin, target, up) -> str | None:
    """What is wrong with a camera given as origin, target and up (None: nothing)."""
    o, t, u = number_vector(origin, 3), number_vector(target, 3), number_vector(up, 3)
    for name, value, vector in (("origin", origin, o), ("target", target, t), ("up", up, u)):
        if vector is None:
            return f"\"{name}\" must be three finite numbers [x, y, z], got {show(value)}"
    gap = np.linalg.norm(np.subtract(t, o))
    if not gap > 1e-9 * (1.0 + np.linalg.norm(o)):
        return f"\"origin\" and \"target\" are the same point {show(o)}: the camera looks nowhere"
    if not np.linalg.norm(u) > 1e-12:
        return "\"up\" is the zero vector"
    return None


def to_world_problem(matrix) -> str | None:
    """What is wrong with a camera-to-world matrix (None: a rotation and a translation, as Mitsuba needs)."""
    shaped = (isinstance(matrix, (list, tuple)) and len(matrix) == 4
              and all(isinstance(row, (list, tuple)) and len(row) == 4 for row in matrix))
    if not shaped or not all(is_number(x) for row in matrix for x in row):
        return f"\"to_world\" must be a 4x4 matrix of numbers (4 rows of 4), got {show(matrix)}"
    if not all(is_finite(x) for row in matrix for x in row):
        return "\"to_world\" has a non-finite entry (NaN or infinity)"
    m = np.asarray(matrix, np.float64)
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        return f"\"to_world\" must be affine (last row [0, 0, 0, 1]), got last row {show(m[3].tolist())}"
    rotation = m[:3, :3]
    if abs(np.linalg.det(rotation)) < 1e-6:
        return "\"to_world\" is singular (its 3x3 part has no inverse): not a camera"
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=ORTHONORMAL_TOLERANCE):
        return ("\"to_world\" scales or shears (its 3x3 part is not orthonormal); Mitsuba's cameras take "
                "a rotation and a translation only")
    return None


def read_cameras(path: Path) -> dict:
    """A ``cameras.json`` read and checked: every problem is an ``AssetError`` naming the file (and the view)."""
    from scenes.errors import AssetError

    def refuse(problem):
        raise AssetError(path, problem)

    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as error:
        raise AssetError(path, f"cannot read the cameras file ({error.strerror or error})") from None
    except UnicodeDecodeError:
        raise AssetError(path, "the cameras file is not UTF-8 text") from None

    # NaN and Infinity literals are read as numbers (Python writes them so), to be refused below by the
    # view that holds them.
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise AssetError(path, f"invalid JSON: {' '.join(str(error).split())}") from None
    if not isinstance(data, dict):
        refuse(f"must hold a JSON object {{\"views\": [...]}}, got {type(data).__name__}")
    for key in data:
        if key not in CAMERAS_KEYS:
            refuse(f"has no key {show(key)}{suggest(key, CAMERAS_KEYS)}; known keys: {', '.join(CAMERAS_KEYS)}")
    views = data.get("views")
    if not isinstance(views, list) or not views:
        refuse("needs a non-empty list \"views\"")
    if len(views) > MAX_VIEWS:
        refuse(f"has {len(views)} views, more than {MAX_VIEWS}")
    if "fov" in data and fov_problem(data["fov"]):
        refuse(fov_problem(data["fov"]))
    held = data.get("held_out", [])
    if not isinstance(held, list) or not all(isinstance(name, str) for name in held):
        refuse(f"\"held_out\" must be a list of image names, got {show(held)}")
    for i, view in enumerate(views):
        problem = _view_problem(view)
        if problem:
            name = view.get("image") if isinstance(view, dict) else None
            refuse(f"views[{i}] {problem}" + (f" (image {name!r})" if isinstance(name, str) else ""))
    images = [view["image"] for view in views]
    for name in held:
        if name not in images:
            refuse(f"\"held_out\" names {name!r}, which no view has{suggest(name, images)}")
    return data


def _view_problem(view) -> str | None:
    """What is wrong with one entry of ``views`` (None: nothing), phrased to follow ``views[i]``."""
    if not isinstance(view, dict):
        return f"must be an object with \"image\" and a camera, got {show(view)}"
    for key in view:
        if key not in VIEW_KEYS:
            return f"has no key {show(key)}{suggest(key, VIEW_KEYS)}; known keys: {', '.join(VIEW_KEYS)}"
    if not isinstance(view.get("image"), str) or not view["image"].strip():
        return "has no \"image\" (the image file's name, in the images folder)"
    if "fov" in view and fov_problem(view["fov"]):
        return fov_problem(view["fov"])
    if "to_world" in view:
        if any(k in view for k in ("origin", "target", "up")):
            return "gives both \"to_world\" and \"origin\"/\"target\"/\"up\"; give one camera"
        return to_world_problem(view["to_world"])
    if not all(k in view for k in ("origin", "target")):
        return "needs \"to_world\" or \"origin\" and \"target\""
    return look_at_problem(view["origin"], view["target"], view.get("up", [0.0, 1.0, 0.0]))


def _target_image(path: Path) -> np.ndarray:
    """A target image as finite linear RGB (a grey image is repeated into the three channels)."""
    from scenes.errors import AssetError
    from scenes.images import read_image

    image = read_image(path, "srgb")
    image = image[..., :3] if image.shape[-1] >= 3 else np.repeat(image[..., :1], 3, axis=-1)
    height, width = image.shape[:2]
    if max(height, width) > MAX_RESOLUTION:
        raise AssetError(path, f"is {width}x{height}; a target may be at most {MAX_RESOLUTION} pixels a side")
    bad = int(np.count_nonzero(~np.isfinite(image)))
    if bad:
        raise AssetError(path, f"has {bad} non-finite values (NaN or infinity); a target must be finite")
    return np.ascontiguousarray(image, np.float32)


def load_targets(config, scene_up=(0, 1, 0)) -> tuple[list, list, list, list]:
    """Images and sensors from ``target.images`` and its ``cameras.json``: (sensors, images, held sensors, held images).

    The whole cameras.json is checked before any image is read; every problem is one ``AssetError``
    naming the file, and the view where it is one view's.
    """
    from scenes.errors import AssetError

    t = config.target
    folder = config.resolve_path(t.images)
    if not folder.is_dir():
        raise AssetError(folder, "no such folder (target.images)")
    cameras_path = config.resolve_path(t.cameras) if t.cameras else folder / "cameras.json"
    data = read_cameras(cameras_path)
    held_names = set(data.get("held_out", []))
    sensors, images, held_sensors, held_images = [], [], [], []
    pixels = 0
    for i, view in enumerate(data["views"]):
        image = _target_image(folder / view["image"])
        pixels += image.shape[0] * image.shape[1]
        if pixels > MAX_TARGET_PIXELS:
            raise AssetError(cameras_path, f"the views' images hold more than {MAX_TARGET_PIXELS} pixels together "
                                           f"(at views[{i}]); use fewer or smaller images")
        fov = view.get("fov", data.get("fov", t.fov))
        to_world = (mi.ScalarTransform4f(np.asarray(view["to_world"], np.float64).tolist())
                    if "to_world" in view else None)
        try:
            sensor = make_sensor(view.get("origin", [0, 0, 1]), view.get("target", [0, 0, 0]),
                                 view.get("up", list(scene_up)), fov, image.shape[1], image.shape[0],
                                 to_world=to_world)
        except RuntimeError as error:  # Mitsuba's own refusal, which the checks above should have caught
            last = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
            raise AssetError(cameras_path, f"views[{i}]: Mitsuba refused the camera: {last}") from None
        if view["image"] in held_names:
            held_sensors.append(sensor)
            held_images.append(image)
        else:
            sensors.append(sensor)
            images.append(image)
    if not sensors:
        raise AssetError(cameras_path, "every view is held out; nothing is left to fit")
    return sensors, images, held_sensors, held_images


# ---------------------------------------------------------------- observation
def _first_hits(scene, sensor, shapes, jitter: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(uv (N, 2), hit (N,) bool) of the ``jitter``² samples of every pixel of ``sensor``, pixel by pixel in
    row-major order: the UV of the first surface each one meets, and whether that surface is one of ``shapes``."""
    pointers = [mi.ShapePtr(s) for s in shapes]
    w, h = (int(v) for v in sensor.film().size())
    n = w * h * jitter * jitter
    idx = dr.arange(mi.UInt32, n)
    sub = idx % (jitter * jitter)
    pix = idx // (jitter * jitter)
    ox = (mi.Float(sub % jitter) + 0.5) / jitter
    oy = (mi.Float(sub // jitter) + 0.5) / jitter
    pos = mi.Point2f((mi.Float(pix % w) + ox) / w, (mi.Float(pix // w) + oy) / h)
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    si = scene.ray_intersect(ray)
    hit = si.is_valid()
    mask = mi.Bool(False)
    for p in pointers:
        mask |= dr.eq(si.shape, p) if hasattr(dr, "eq") else (si.shape == p)
    hit &= mask
    return np.stack([si.uv.x.numpy(), si.uv.y.numpy()], -1), hit.numpy()


def uv_observations(scene, sensors, shapes, jitter: int = 1) -> np.ndarray:
    """UVs (N, 2) in [0, 1) of the pixel samples (``jitter``² per pixel) that hit ``shapes`` directly."""
    out = []
    for sensor in sensors:
        uv, hit = _first_hits(scene, sensor, shapes, jitter)
        out.append(uv[hit])
    uv = np.concatenate(out) if out else np.zeros((0, 2))
    return np.mod(uv, 1.0)


def texel_of(uv, shape) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of the texel of an (h, w) grid ``shape`` that each UV (N, 2) in [0, 1) falls in."""
    h, w = int(shape[0]), int(shape[1])
    return np.clip((uv[:, 1] * h).astype(int), 0, h - 1), np.clip((uv[:, 0] * w).astype(int), 0, w - 1)


def pixel_texels(scene, sensor, shapes, shape) -> np.ndarray:
    """(H, W) int: for each pixel of ``sensor``, the row-major index of the texel of an (h, w) grid ``shape`` that its
    centre sees on ``shapes`` (as ``splat_counts`` counts it), or -1 where it sees none of them."""
    uv, hit = _first_hits(scene, sensor, shapes)
    y, x = texel_of(np.mod(uv, 1.0), shape)
    width, height = (int(v) for v in sensor.film().size())
    return np.where(hit, y * int(shape[1]) + x, -1).reshape(height, width)


def splat_counts(uv, shape) -> np.ndarray:
    """Pixel observations per texel of an (h, w) map: each UV sample counts for the texel it falls in."""
    counts = np.zeros((int(shape[0]), int(shape[1])))
    if len(uv) == 0:
        return counts
    np.add.at(counts, texel_of(uv, shape), 1.0)
    return counts


__all__ = ["procedural_environment", "build_scene_dict", "load_scene", "place_cameras", "make_sensor",
           "render_targets", "load_targets", "read_cameras", "fov_problem", "look_at_problem", "to_world_problem",
           "uv_observations", "pixel_texels", "texel_of", "splat_counts", "shapes_for_key", "bounding_sphere",
           "view_directions"]
