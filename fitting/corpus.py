"""The corpus of fitting cases (issue 9): procedural cases built to break a method, and the real assets.

Every case is a plain config table as ``fitting.config_from_dict`` reads it, and it sets only
``[scene]``, ``[target]`` and the fitted ``params``; the runner (``benchmarks/corpus.py``, or a study
naming the case: ``corpus = "dark"``, docs/studies.md) adds the time budget. Nothing here tunes the
method (no ladder, rate or lighting per case): the method's defaults must do the rest, as they must on
a user's asset.

Procedural cases (no asset needed; every truth is generated here, seeded):

- ``atlas``: a sphere UV-unwrapped into 54 small shuffled, turned islands with gutters
  (``scenes.meshes.AtlasSphere``); roughness and metallic truths defined on the surface, so that they
  are continuous on the sphere and torn apart in the atlas;
- ``dark``: metal against dielectric where the base colour's luminance is 0.02-0.1;
- ``rough_low`` / ``rough_high``: roughness truths in [0.02, 0.05] and in [0.9, 1];
- ``piecewise``: roughness and metallic constant per base-colour region (the truth follows the colour);
- ``smooth``: low-frequency roughness and metallic fields;
- ``fine_detail``: roughness whose stripes (4 texels a period on a 512² map) are finer than the views'
  pixels: only their mean can be seen;
- ``uniform_sky``: roughness of a dielectric under a uniform white sky, which hardly reveals it (measured
  at 32², 256 spp: from roughness 0.2 to 0.5 the face-on pixels change by 1 %, within the render noise;
  only the grazing rim keeps a signal of a few per cent; tests/scenes/test_corpus_cases.py).

Real cases (skipped where ``../shared/assets`` or ``$PBRFIT_ASSETS`` lacks the file): WaterBottle under
the ``sky`` and under two LDR panoramas, TwoSidedPlane, the Duck (whose roughness and metallic are one value
each: no method change was measured on it before it joined), the course's metalness sphere and bump plane
in the set-ups of ``examples/metalness.toml`` and ``examples/bump_height.toml``; each also as a joint fit
(``*_joint``) where the base colour is unknown too.

``cases()`` returns {name: builder}; a builder returns a case dict (``title``, ``config``, ``kind``)
or None when its asset is absent. The cases live in the package (not beside the benchmark) so that a
study run from an installed pbrfit, on any Dask worker, builds the same case by its name
(``study_config``, ``scene_function``); ``benchmarks/corpus_cases.py`` re-exports this module.
"""
from __future__ import annotations

import copy
import difflib
import functools
from pathlib import Path

import numpy as np

#: The issue's budget per case, on a 2-core CPU.
SECONDS = 120.0
#: The views of every procedural case: the issue's measurement set-up (8 views at 128²).
VIEWS = {"views": 8, "resolution": 128, "spp": 64, "held_out": 2, "elevation": [-20, 50]}
#: Texture side of the procedural truths.
SIZE = 256
#: Rec. 709 luminance weights (linear RGB).
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


# ---------------------------------------------------------------- procedural truths
def _uv(size: int = SIZE):
    centres = (np.arange(size) + 0.5) / size
    return np.meshgrid(centres, centres)


def voronoi_regions(size: int = SIZE, count: int = 6, seed: int = 0) -> np.ndarray:
    """(size, size) int: the nearest of ``count`` seeded sites, wrapping in u (a sphere's longitude)."""
    rng = np.random.default_rng(seed)
    sites = rng.uniform(0, 1, (count, 2))
    u, v = _uv(size)
    du = np.abs(u[..., None] - sites[:, 0])
    du = np.minimum(du, 1 - du)
    return np.argmin(du ** 2 + (v[..., None] - sites[:, 1]) ** 2, axis=-1)


def with_luminance(colours, low: float, high: float, seed: int = 0) -> np.ndarray:
    """Colours (N, 3) rescaled so that each one's luminance is drawn in [low, high]."""
    colours = np.asarray(colours, np.float64)
    target = np.random.default_rng(seed).uniform(low, high, len(colours))
    return colours * (target / (colours @ LUMINANCE))[:, None]


def luminance(rgb) -> np.ndarray:
    return np.asarray(rgb, np.float64) @ LUMINANCE


def smooth(size: int = SIZE, low: float = 0.0, high: float = 1.0, seed: int = 0, waves: int = 3) -> np.ndarray:
    """A low-frequency field in [low, high]: a few seeded sinusoids, periodic in u."""
    rng = np.random.default_rng(seed)
    u, v = _uv(size)
    field = np.zeros_like(u)
    for _ in range(waves):
        ku, kv, phase = rng.integers(1, 3), rng.uniform(0.5, 2.0), rng.uniform(0, 2 * np.pi)
        field += np.sin(2 * np.pi * (ku * u + kv * v) + phase)
    field = (field - field.min()) / (np.ptp(field) or 1.0)
    return low + (high - low) * field


def region_palette(count: int, seed: int = 0) -> np.ndarray:
    """``count`` distinct mid-bright colours (linear RGB)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(0.1, 0.8, (count, 3))


# ---------------------------------------------------------------- scenes
def _texture(array, colour: bool = False) -> dict:
    from scenes.images import bitmap_texture

    array = np.asarray(array, np.float32)
    array = array[..., None] if array.ndim == 2 else array
    return bitmap_texture(array, "linear", 3 if colour else 1)


def _value(value, colour: bool = False):
    """A float or RGB constant, or an array as a texture."""
    if np.ndim(value) >= 2:
        return _texture(value, colour)
    if colour:
        return {"type": "rgb", "value": [float(x) for x in np.resize(np.asarray(value, float), 3)]}
    return float(value)


def pbr_sphere(base_color, roughness, metallic, emitter: dict | None = None):
    """A function returning a scene dict: a ``gltf_pbr`` sphere (poles on +y) with these truths."""
    import mitsuba as mi

    def build():
        scene = {"ball": {"type": "sphere", "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90.0),
                          "bsdf": {"type": "gltf_pbr", "base_color": _value(base_color, True),
                                   "roughness": _value(roughness), "metallic": _value(metallic)}}}
        if emitter is not None:
            scene["sky"] = dict(emitter)
        return scene
    return build


def _procedural(title: str, scene_dict, params, environment: str | None = "sky", truth: dict | None = None):
    return {"title": title, "kind": "procedural", "truth": truth or {},
            "config": {"scene": {"scene_dict": scene_dict, "environment": environment, "max_depth": 2},
                       "target": dict(VIEWS), "fit": {"params": list(params)}}}


def atlas_sphere():
    """The shared atlas of the ``atlas`` case (54 islands on an 8 x 8 grid)."""
    from scenes.meshes import AtlasSphere

    return AtlasSphere(patches=3, gutter=0.12, quads=4, seed=9)


def case_atlas():
    atlas = atlas_sphere()
    # Truths on the surface: roughness varies with position (a few waves), metallic is a band.
    roughness = atlas.bake(lambda p: 0.45 + 0.3 * np.sin(3 * p[:, 0] + 2 * p[:, 1]) * np.cos(2 * p[:, 2]), SIZE)
    metallic = atlas.bake(lambda p: (np.sin(2.5 * p[:, 1] + p[:, 0]) > 0).astype(float), SIZE, fill=0.0)
    base = atlas.bake(lambda p: 0.25 + 0.5 * np.abs(p), SIZE)

    def build():
        bsdf = {"type": "gltf_pbr", "base_color": _texture(base, True), "roughness": _texture(roughness),
                "metallic": _texture(metallic)}
        return {"ball": atlas.mesh("atlas_sphere", bsdf)}
    return _procedural("fragmented atlas: 54 shuffled islands", build, ["roughness", "metallic"],
                       truth={"atlas": atlas, "roughness": roughness, "metallic": metallic, "base_color": base})


def case_dark():
    regions = voronoi_regions(count=8, seed=2)
    colours = with_luminance(region_palette(8, seed=2), 0.02, 0.1, seed=2)
    base = colours[regions]
    metallic = (regions % 2).astype(float)  # half the regions metal, half dielectric
    return _procedural("dark base colours (luminance 0.02-0.1): metal or dielectric",
                       pbr_sphere(base, 0.3, metallic), ["metallic"],
                       truth={"base_color": base, "metallic": metallic, "regions": regions})


def case_rough_low():
    roughness = smooth(low=0.02, high=0.05, seed=3)
    return _procedural("roughness near 0 (0.02-0.05), gold", pbr_sphere([0.9, 0.65, 0.3], roughness, 1.0),
                       ["roughness"], truth={"roughness": roughness})


def case_rough_high():
    roughness = smooth(low=0.9, high=1.0, seed=4)
    return _procedural("roughness near 1 (0.9-1), gold", pbr_sphere([0.9, 0.65, 0.3], roughness, 1.0),
                       ["roughness"], truth={"roughness": roughness})


def case_piecewise():
    regions = voronoi_regions(count=6, seed=5)
    rng = np.random.default_rng(5)
    base = region_palette(6, seed=5)[regions]
    roughness = rng.uniform(0.15, 0.85, 6)[regions]
    metallic = np.array([0, 1, 0, 1, 1, 0], float)[regions]
    return _procedural("piecewise constant, following the base colour (6 regions)",
                       pbr_sphere(base, roughness, metallic), ["roughness", "metallic"],
                       truth={"base_color": base, "roughness": roughness, "metallic": metallic, "regions": regions})


def case_smooth():
    roughness = smooth(low=0.2, high=0.8, seed=6)
    metallic = smooth(low=0.1, high=0.9, seed=7)
    return _procedural("smooth fields", pbr_sphere([0.7, 0.5, 0.35], roughness, metallic),
                       ["roughness", "metallic"], truth={"roughness": roughness, "metallic": metallic})


def case_fine_detail():
    size = 512
    u, _ = _uv(size)
    # 128 periods around the sphere: 4 texels a period, about 0.4 of a view pixel at the equator.
    roughness = 0.5 + 0.35 * np.sign(np.sin(2 * np.pi * 128 * u))
    return _procedural("detail finer than the views' pixels (512² stripes, 4 texels a period)",
                       pbr_sphere([0.9, 0.65, 0.3], roughness, 1.0), ["roughness"],
                       truth={"roughness": roughness, "period_texels": 4, "size": size})


#: The uniform white sky of ``uniform_sky``: the same radiance from every direction.
WHITE_SKY = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}


def case_uniform_sky():
    roughness = smooth(low=0.2, high=0.8, seed=8)
    return _procedural("roughness of a dielectric under a uniform white sky",
                       pbr_sphere([0.5, 0.5, 0.5], roughness, 0.0, emitter=WHITE_SKY), ["roughness"],
                       environment=None, truth={"roughness": roughness})


PROCEDURAL = {"atlas": case_atlas, "dark": case_dark, "rough_low": case_rough_low, "rough_high": case_rough_high,
              "piecewise": case_piecewise, "smooth": case_smooth, "fine_detail": case_fine_detail,
              "uniform_sky": case_uniform_sky}


# ---------------------------------------------------------------- real assets
#: The two LDR panoramas WaterBottle is fitted under (besides the ``sky``): photographs, not test patterns.
PANORAMAS = ("footprint_court", "helipad")
#: The views of the glTF cases: examples/waterbottle.toml's.
GLTF_VIEWS = {"views": 8, "resolution": 128, "spp": 64, "held_out": 2, "elevation": [-20, 50]}


def _asset(*parts):
    from scenes.assets import asset

    return asset(*parts)


#: The ``[target]`` tables of examples/metalness.toml and examples/bump_height.toml: the course's set-up of
#: those cases, written here so that an installed package (which has no examples/) builds the same case;
#: tests/fitting/test_corpus.py checks that they still match the example files.
EXAMPLE_TARGETS = {
    "metalness.toml": {"views": 8, "resolution": 96, "spp": 64, "elevation": [-30, 50]},
    "bump_height.toml": {"views": 6, "resolution": 128, "spp": 64, "placement": "upper", "up": [0, 0, 1],
                         "elevation": [55, 85], "distance": 1.6},
}


def _example_target(name: str) -> dict:
    """The ``[target]`` table of an example config: the course's set-up of that case."""
    return {key: (list(value) if isinstance(value, list) else value)
            for key, value in EXAMPLE_TARGETS[name].items()}


def _real(title: str, scene: dict, target: dict, params, colour: str, joint: bool):
    params = list(params) + ([colour] if joint else [])
    return {"title": title + (f"; {colour} unknown too" if joint else ""), "kind": "real", "truth": {},
            "config": {"scene": scene, "target": dict(target), "fit": {"params": params}}}


def _waterbottle(environment: str, joint: bool):
    model = _asset("models", "WaterBottle", "WaterBottle.gltf")
    if model is None:
        return None
    if environment != "sky":
        panorama = _asset("envmaps", f"{environment}.jpg")
        if panorama is None:
            return None
        environment = str(panorama)
    light = Path(environment).stem
    return _real(f"WaterBottle under {light}", {"gltf": str(model), "environment": environment, "max_depth": 2},
                 GLTF_VIEWS, ["roughness", "metallic"], "base_color", joint)


def _two_sided_plane(joint: bool):
    model = _asset("models", "TwoSidedPlane", "TwoSidedPlane.gltf")
    if model is None:
        return None
    return _real("TwoSidedPlane under the sky", {"gltf": str(model), "environment": "sky", "max_depth": 2},
                 GLTF_VIEWS, ["roughness", "metallic"], "base_color", joint)


def _duck(joint: bool):
    """The course's Duck, held out from the method's development: its material has a base-colour texture and no
    metallic-roughness one, so its roughness (glTF's default factor, 1) and metallic (0) are one value each."""
    model = _asset("models", "Duck", "Duck.glb")
    if model is None:
        return None
    return _real("Duck under the sky (roughness and metallic: the material's factors)",
                 {"gltf": str(model), "environment": "sky", "max_depth": 2},
                 GLTF_VIEWS, ["roughness", "metallic"], "base_color", joint)


def _metalness(joint: bool):
    """examples/metalness.toml's scene and views; the phong plugin's base colour is ``diffuse``."""
    path = _asset("tp", "metalnessmap.png")
    if path is None:
        return None
    return _real("course metalness sphere (metalnessmap.png, phong)",
                 {"preset": "phong_metalness", "options": {"metalness": str(path)}, "max_depth": 2},
                 _example_target("metalness.toml"), ["metalness"], "diffuse", joint)


def _bump(joint: bool):
    """examples/bump_height.toml's scene and views; the base colour is the diffuse ``reflectance`` under it."""
    path = _asset("tp", "bumpmap.png")
    if path is None:
        return None
    return _real("course bump plane (bumpmap.png, photometric lights)",
                 {"preset": "bump", "options": {"height": str(path), "lighting": "photometric"}, "max_depth": 2},
                 _example_target("bump_height.toml"), ["height"], "reflectance", joint)


def _real_cases() -> dict:
    builders = {"waterbottle_sky": lambda joint: _waterbottle("sky", joint)}
    for name in PANORAMAS:
        builders[f"waterbottle_{name}"] = lambda joint, name=name: _waterbottle(name, joint)
    builders.update(two_sided_plane=_two_sided_plane, duck=_duck, metalness=_metalness, bump=_bump)
    cases = {}
    for name, build in builders.items():
        cases[name] = lambda build=build: build(False)
        cases[f"{name}_joint"] = lambda build=build: build(True)
    return cases


REAL = _real_cases()


def cases() -> dict:
    """Every case by name: the procedural ones, then the real ones (each also ``*_joint``)."""
    return {**PROCEDURAL, **REAL}


# ---------------------------------------------------------------- cases by name (studies)
#: A study's corpus run stops on its seconds, as the corpus benchmark's do: a step cap no budget reaches.
ITERATIONS = 1_000_000


class CaseUnavailable(LookupError):
    """A case name that is not in the corpus, or whose asset is absent here: the message says which."""


@functools.lru_cache(maxsize=None)
def case(name: str) -> dict:
    """The case dict of ``name``, built once per process (the procedural truths are seeded: every process
    that builds it gets the same case). Raises ``CaseUnavailable``."""
    builders = cases()
    if name not in builders:
        close = difflib.get_close_matches(name, list(builders), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise CaseUnavailable(f"no corpus case {name!r}{hint}; the cases are: {', '.join(builders)}")
    built = builders[name]()
    if built is None:
        raise CaseUnavailable(f"corpus case {name!r} needs a course asset that is absent here "
                              "(../shared/assets or $PBRFIT_ASSETS)")
    return built


def study_config(name: str) -> tuple[dict, bool]:
    """``name``'s config as TOML-shaped data, with the corpus runner's budget (its ``SECONDS`` and a step cap
    the seconds always reach first), and whether it needs ``scene_function(name)`` as its ``scene_dict``.

    A procedural case's scene is a Python function, which neither a TOML table nor a run id can hold:
    the config leaves it out and each process that runs the case puts it back by the case's name.
    """
    config = {key: copy.deepcopy(value) for key, value in case(name)["config"].items() if key != "scene"}
    scene = dict(case(name)["config"]["scene"])
    needs_scene = scene.pop("scene_dict", None) is not None
    config["scene"] = copy.deepcopy(scene)
    config["fit"].setdefault("seconds", SECONDS)
    config["fit"].setdefault("iterations", ITERATIONS)
    return config, needs_scene


def scene_function(name: str):
    """The scene-dict function of a procedural case (None for a real case, whose scene is a file)."""
    return case(name)["config"]["scene"].get("scene_dict")


__all__ = ["cases", "case", "study_config", "scene_function", "CaseUnavailable", "PROCEDURAL", "REAL", "SECONDS",
           "ITERATIONS", "VIEWS", "EXAMPLE_TARGETS", "atlas_sphere", "voronoi_regions", "with_luminance",
           "luminance", "smooth", "pbr_sphere", "WHITE_SKY"]
