"""The fit's configuration: dataclasses read from a TOML file.

A config has three tables, ``[scene]``, ``[target]`` and ``[fit]``; every key
but the scene source and ``fit.params`` has a default (docs/fitting.md has
the table). ``load_config(path)`` reads and checks it; every mistake raises
``ConfigError`` whose message is one line naming the file and the key
("fit.toml: fit.lr must be a positive number, got -1").

What is refused, everywhere in the three tables (nested lists and tables
included): a non-finite number (``nan``, ``inf``), a boolean where a number
is meant, a list of the wrong length or an empty one, a value outside its
range, and sizes past the limits below (chosen far above any real fit, so
that a typo fails at once instead of running out of memory or time). The
checks that need the scene (is ``roughness`` a parameter of it, is 5 inside
its declared range) are made when the scene is loaded.

Example::

    [scene]
    preset = "pbr_spheres"          # or gltf = "model.glb"
    environment = "sky"             # an image, a cube-map folder, or "sky"

    [target]
    synthetic = true                # render targets from the scene's own materials
    views = 8
    resolution = 128
    spp = 64

    [fit]
    params = ["roughness", "metallic"]
    iterations = 300
    spp = 2

    [fit.init]
    roughness = 0.5
    metallic = "truth"
"""
from __future__ import annotations

import difflib
import math
import numbers
from dataclasses import dataclass, field, fields
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11: the same parser, published separately
    import tomli as tomllib


class ConfigError(ValueError):
    """A user error in a fit configuration: one line naming the file and the problem."""

    def __init__(self, problem: str, path=None):
        self.path = path
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


LOSSES = ("l2", "l1", "relative", "tonemapped")
MAPPINGS = ("auto", "sigmoid", "clamp")
SCHEDULES = ("constant", "cosine", "step")
REPRESENTATIONS = ("auto", "map", "constant")
PLACEMENTS = ("sphere", "upper", "ring")

# ---------------------------------------------------------------- limits
# Far above any real fit; past them a value is a typo, and running it would exhaust memory or time
# (as reported before these limits: views = 100000 ran 30 s silently, metric_resolution = 20000
# peaked at 17 GB). docs/reliability.md lists them with what a fit at each limit costs.
#: Views around the object (fitted plus held out), and views per step.
MAX_VIEWS = 256
#: Target image side, in pixels.
MIN_RESOLUTION, MAX_RESOLUTION = 8, 4096
#: All target pixels together (every view is kept in memory twice, as an array and as a tensor):
#: 2**26 pixels are 0.8 GB per copy, e.g. 256 views of 512² or 4 views of 4096².
MAX_TARGET_PIXELS = 2 ** 26
#: Samples per pixel, of the targets and of a fit step.
MAX_SPP = 4096
#: Map resolutions of the fit (start_resolution, max_resolution) and of its error metric.
MAX_MAP_RESOLUTION = 4096
#: Path depth of the integrator.
MAX_PATH_DEPTH = 64
#: Camera distance, in bounding radii: past it the object is a few pixels wide.
MAX_DISTANCE = 1000.0
#: Environment scale: past it a bright sky overflows float32 radiance.
MAX_ENVIRONMENT_SCALE = 1e6
#: Adam's rates, in latent units (a sigmoid's whole range is about 10 of them).
MAX_RATE = 100.0
#: Seeds: the loop derives render seeds from them as 32-bit integers (seed * 7919 + ...).
MAX_SEED = 65535

#: Options that existed only to repeat a measurement that rejected them (docs/fitting.md); a config
#: that still sets one is told so, with the clause that measured against it.
REMOVED = {
    "batch_views": "all views in one batch render per step was worse at equal time "
                   "(WaterBottle 0.065 / 0.150 against 0.051 / 0.121)",
    "ladder_split": "sharing the ladder's budget by texel count did not pay "
                    "(WaterBottle 0.060 / 0.165 against 0.051 / 0.121); the finest level gets the second half",
    "regularizer": "a TV regulariser flattened the weakly lit texels (metalness RMSE 0.35 against 0.12 without)",
    "reg_weight": "a TV regulariser flattened the weakly lit texels (metalness RMSE 0.35 against 0.12 without)",
    "smoothing": "Sobolev preconditioning slowed the bump fit (0.197 against 0.134 in 60 s)",
    "adam_normalise": "one Adam normaliser per map slowed the bump fit (0.215 against 0.134 in 60 s)",
    "select": "choosing the answer on the held-out views helped once in three runs and hurt twice",
    "select_every": "choosing the answer on the held-out views helped once in three runs and hurt twice",
    "optimizer": "nothing read it: the optimiser is Adam",
}


@dataclass
class SceneConfig:
    """Where the scene comes from. Exactly one of ``gltf``, ``preset``, ``scene_dict``."""
    gltf: str | None = None
    preset: str | None = None
    #: Overrides passed to ``scenes.preset(name, **options)`` or ``scenes.load_gltf(path, **options)``.
    options: dict = field(default_factory=dict)
    #: An equirectangular image, a cube-map folder, ``"sky"``, or None (keep the scene's own).
    environment: str | None = None
    environment_scale: float = 1.0
    #: Extra Mitsuba emitter dicts, e.g. ``{type = "point", position = [0, 3, 3], intensity = 20.0}``.
    lights: list = field(default_factory=list)
    #: The differentiable integrator used for targets and fit alike.
    integrator: str = "prb"
    max_depth: int = 3
    #: Python only (not from TOML): an in-memory Mitsuba scene dict, or a function returning one
    #: (needed when the dict holds loaded objects such as meshes, which a scene must not share).
    scene_dict: object = None


@dataclass
class TargetConfig:
    synthetic: bool = True
    #: A folder of images and a ``cameras.json`` (when ``synthetic = false``).
    images: str | None = None
    cameras: str | None = None
    views: int = 8
    #: Extra views, never fitted, on which the image PSNR is measured.
    held_out: int = 2
    resolution: int | list = 128
    spp: int = 64
    fov: float = 35.0
    placement: str = "sphere"
    #: World up axis for camera placement (glTF: +Y).
    up: list = field(default_factory=lambda: [0.0, 1.0, 0.0])
    #: Elevation range in degrees for ``upper``/``sphere`` placement.
    elevation: list = field(default_factory=lambda: [-30.0, 60.0])
    #: Distance from the object's centre in bounding radii (None: fit the object in the frame).
    distance: float | None = None


#: Target keys that only place synthetic cameras: with ``synthetic = false`` the cameras.json decides.
_SYNTHETIC_ONLY = ("views", "held_out", "resolution", "spp", "placement", "up", "elevation", "distance")


@dataclass
class FitSettings:
    params: list = field(default_factory=list)
    #: Per parameter: a number (or RGB list) to start from, or ``"truth"``. Parameters not fitted but named
    #: here are held at that value; those not named keep the scene's value.
    init: dict = field(default_factory=dict)
    #: Physical range per fitted parameter, e.g. {shininess = [1, 500]} (defaults: fitting.params.DEFAULT_RANGES).
    ranges: dict = field(default_factory=dict)
    iterations: int = 300
    #: Optional time budget in seconds; the fit stops when it is spent (the schedule then follows the clock).
    seconds: float | None = None
    spp: int = 8
    #: Views rendered per step (0: all the fitted views).
    views_per_step: int = 1
    loss: str = "l2"
    #: Latent -> physical: "sigmoid", "clamp" (projected steps), or "auto": sigmoid, but clamp for a
    #: parameter seen only up to an offset (a height: its [0, 1] range is a convention, and a sigmoid would
    #: slow the relief's tops and bottoms by its vanishing slope; measured on bumpmap.png at 256², 60 s:
    #: RMSE 0.069 with clamp against 0.081 with sigmoid at twice the rate).
    mapping: str = "auto"
    #: "map" (a texture), "constant" (one value per channel), or "auto" (as the scene has it).
    representation: str = "auto"
    #: Coarse-to-fine ladder: start resolution and finest resolution ("auto": what the views can constrain).
    start_resolution: int = 8
    max_resolution: int | str = "auto"
    #: For max_resolution = "auto": at least this many pixel observations per seen texel, on average.
    pixels_per_texel: float = 6.0
    #: Adam's rate in latent units, for maps. Measured on the demo fit (60 s): 0.25 ends at roughness RMSE
    #: 0.11, 0.05 at 0.06: Adam normalises the gradient's size away, so where a texel's gradient is mostly
    #: noise a large rate becomes a random walk of that size (docs/fitting.md).
    lr: float = 0.05
    #: The rate for constants (one value seen by every pixel: little noise, a large step is safe).
    constant_lr: float = 0.25
    schedule: str = "cosine"
    final_lr_fraction: float = 0.1
    #: Iterate averaging: the answer is a running average of the iterates at the current level, with this
    #: decay (0: off). Averages the gradient noise out of the maps at no extra renders.
    averaging: float = 0.95
    beta1: float = 0.8
    beta2: float = 0.99
    #: Per step, a map's detail beyond its ladder's coarser level shrinks by the rate times this (fitting/latents.py
    #: ``shrink_detail``, a decoupled decay in latent units): the texels the views do not pull stop walking. 0: off.
    detail_decay: float = 0.3
    #: For this last share of the budget the decay is off, and a copy of the latents goes on with it (each step
    #: of the share renders both); after the last step each map keeps its released version only where the views
    #: prefer it (fitting/release.py). 0: never released. A quarter: measured on all twenty corpus cases at equal
    #: renders (docs/fitting.md, "The release made the default").
    detail_release: float = 0.25
    seed: int = 0
    checkpoint_every: int = 25
    #: Guards: factor on the rate after a non-finite step; consecutive skips before giving up;
    #: stop when the smoothed loss exceeds ``divergence_factor`` times its best.
    nan_lr_factor: float = 0.5
    max_skipped: int = 8
    divergence_factor: float = 20.0
    #: Resolution at which map errors are measured (None: the finest fitted resolution).
    metric_resolution: int | None = None
    #: Resample and render maps within their meshes' UV islands (fitting/islands.py), so that no coarse level blends
    #: two islands' texels. On by default since a region model is judged at its own grid (measured on the corpus's
    #: seven cases with several islands: docs/fitting.md, "Maps that respect the atlas"); a map of one island is
    #: fitted as before either way.
    islands: bool = True
    #: Start the colour parameters from the targets (fitting/colour_start.py): a few majorise-minimise steps of
    #: the least squares in them, the others at their start. Measured on TwoSidedPlane's joint fit (docs/fitting.md).
    colour_start: bool = True
    #: After the last step, every texel's uncertainty and the model choice (fitting/uncertainty.py, select.py).
    #: false: the maps are the optimiser's estimates, with no uncertainty/ and no model chosen (the report warns);
    #: a later ``--resume`` with it true analyses the finished fit (it may change on resume, as the budget may).
    analysis: bool = True
    #: Show a progress bar.
    progress: bool = True


@dataclass
class FitConfig:
    scene: SceneConfig = field(default_factory=SceneConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    fit: FitSettings = field(default_factory=FitSettings)
    #: Folder against which relative paths in the config resolve.
    base_dir: Path = field(default_factory=Path.cwd)
    source: str | None = None

    def resolve_path(self, value: str) -> Path:
        path = Path(value).expanduser()
        return path if path.is_absolute() else (self.base_dir / path)


# ---------------------------------------------------------------- value checks
def show(value, limit: int = 60) -> str:
    """A value as the user wrote it, on one line and short enough for a message."""
    text = "true" if value is True else "false" if value is False else repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def suggest(name, options) -> str:
    close = difflib.get_close_matches(str(name), [str(o) for o in options], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def is_number(value) -> bool:
    """A real number, never a boolean (``true`` is not 1 here)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and not _is_numpy_bool(value)


def _is_numpy_bool(value) -> bool:
    return type(value).__name__ == "bool_"


def is_integer(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and not _is_numpy_bool(value)


def is_finite(value) -> bool:
    # Integers are finite however large (math.isfinite would overflow converting them to float).
    return is_integer(value) or (is_number(value) and math.isfinite(value))


def number_vector(value, length: int):
    """``value`` as a list of ``length`` finite floats, or None when it is not one."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        return None
    if not all(is_finite(x) for x in value):
        return None
    return [float(x) for x in value]


def non_finite_entries(value, key: str):
    """(key, value) of every non-finite number in ``value``, nested lists and tables included."""
    if isinstance(value, dict):
        for name, item in value.items():
            yield from non_finite_entries(item, f"{key}.{name}")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            yield from non_finite_entries(item, f"{key}[{i}]")
    elif is_number(value) and not is_finite(value):
        yield key, value


def _interval(lo, hi, lo_open, hi_open) -> str:
    return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


class _Checker:
    """The checks of one config; every failure is a ``ConfigError`` naming the file and the key."""

    def __init__(self, path):
        self.path = path

    def fail(self, problem: str):
        raise ConfigError(problem, self.path)

    def integer(self, key, value, lo=None, hi=None):
        if lo == 1 and hi is None:
            what = "a positive integer"
        elif hi is None:
            what = f"an integer >= {lo}"
        else:
            what = f"an integer in [{lo}, {hi}]"
        if not is_integer(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
            self.fail(f"{key} must be {what}, got {show(value)}")
        return int(value)

    def number(self, key, value, lo=None, hi=None, lo_open=False, hi_open=False, what=None):
        if what is None:
            if lo == 0 and lo_open and hi is None:
                what = "a positive number"
            elif hi is None:
                what = f"a number {'>' if lo_open else '>='} {lo:g}"
            else:
                what = f"a number in {_interval(lo, hi, lo_open, hi_open)}"
        ok = is_finite(value)
        if ok and lo is not None:
            ok = value > lo if lo_open else value >= lo
        if ok and hi is not None:
            ok = value < hi if hi_open else value <= hi
        if not ok:
            self.fail(f"{key} must be {what}, got {show(value)}")
        return value

    def flag(self, key, value):
        if not isinstance(value, bool):
            self.fail(f"{key} must be true or false, got {show(value)}")
        return value

    def choice(self, key, value, options):
        if not isinstance(value, str) or value not in options:
            self.fail(f"{key} must be one of {', '.join(options)}, got {show(value)}"
                      f"{suggest(value, options) if isinstance(value, str) else ''}")
        return value

    def text(self, key, value, what="a non-empty string", optional=False):
        if optional and value is None:
            return None
        if not isinstance(value, str) or not value.strip():
            self.fail(f"{key} must be {what}, got {show(value)}")
        return value


# ---------------------------------------------------------------- the three tables
def _check_scene(s: SceneConfig, check: _Checker):
    named = [n for n in ("gltf", "preset") if getattr(s, n) is not None] + (
        ["scene_dict"] if s.scene_dict is not None else [])
    if len(named) != 1:
        check.fail("[scene] needs exactly one of 'gltf' (a model file) or 'preset' (a preset name)"
                   + (f", got {' and '.join(named)}" if named else ""))
    check.text("scene.gltf", s.gltf, "a model file name (.gltf or .glb)", optional=True)
    check.text("scene.preset", s.preset, "a preset name (see `pbrfit presets`)", optional=True)
    if s.scene_dict is not None and not (isinstance(s.scene_dict, dict) or callable(s.scene_dict)):
        check.fail(f"scene.scene_dict must be a Mitsuba scene dict or a function returning one, "
                   f"got {type(s.scene_dict).__name__}")
    if not isinstance(s.options, dict):
        check.fail(f"scene.options must be a table, e.g. {{ height = \"bump.png\" }}, got {show(s.options)}")
    if s.options and s.scene_dict is not None:
        check.fail("scene.options go to a glTF loader or a preset; a scene_dict takes none (build it with them)")
    check.text("scene.environment", s.environment, "\"sky\", an image file or a cube-map folder", optional=True)
    check.number("scene.environment_scale", s.environment_scale, 0, MAX_ENVIRONMENT_SCALE, lo_open=True)
    if not isinstance(s.lights, list):
        check.fail(f"scene.lights must be a list of emitter tables, got {show(s.lights)}")
    for i, light in enumerate(s.lights):
        _check_light(f"scene.lights[{i}]", light, check)
    check.text("scene.integrator", s.integrator, "a Mitsuba integrator name, e.g. \"prb\"")
    check.integer("scene.max_depth", s.max_depth, 2, MAX_PATH_DEPTH)


def _check_light(key, light, check: _Checker):
    """An emitter table: a type, and the numbers the scene builder converts (colours, a position)."""
    if not isinstance(light, dict) or not isinstance(light.get("type"), str):
        check.fail(f"{key} must be an emitter table with a 'type', e.g. {{type = \"point\", "
                   f"position = [0, 3, 3], intensity = 20.0}}, got {show(light)}")
    for name in ("intensity", "irradiance", "radiance"):
        if name in light:
            value = light[name]
            if not ((is_finite(value) and value >= 0) or (number_vector(value, 3) is not None
                                                          and min(value) >= 0)):
                check.fail(f"{key}.{name} must be a number >= 0 or an RGB list of 3, got {show(value)}")
    if "position" in light and number_vector(light["position"], 3) is None:
        check.fail(f"{key}.position must be [x, y, z], got {show(light['position'])}")


def _check_target(t: TargetConfig, check: _Checker):
    check.flag("target.synthetic", t.synthetic)
    check.text("target.images", t.images, "a folder name", optional=True)
    check.text("target.cameras", t.cameras, "a cameras.json file name", optional=True)
    if not t.synthetic and t.images is None:
        check.fail("target.synthetic = false needs target.images (a folder with the images and a cameras.json)")
    if t.synthetic and (t.images is not None or t.cameras is not None):
        key = "target.images" if t.images is not None else "target.cameras"
        check.fail(f"{key} is read only with synthetic = false (with synthetic = true the targets are rendered); "
                   "set target.synthetic = false or remove it")
    views = check.integer("target.views", t.views, 1, MAX_VIEWS)
    held = check.integer("target.held_out", t.held_out, 0, MAX_VIEWS)
    if views + held > MAX_VIEWS:
        check.fail(f"target.views + target.held_out must be at most {MAX_VIEWS}, got {views + held}")
    t.resolution = _resolution(t.resolution, check)
    check.integer("target.spp", t.spp, 1, MAX_SPP)
    width, height = t.resolution
    if t.synthetic and (views + held) * width * height > MAX_TARGET_PIXELS:
        check.fail(f"target: {views + held} views of {width}x{height} are {(views + held) * width * height} "
                   f"pixels, more than the {MAX_TARGET_PIXELS} the targets may hold in memory; "
                   "use fewer views or a lower resolution")
    check.number("target.fov", t.fov, 1, 170, what="a number of degrees in [1, 170]")
    check.choice("target.placement", t.placement, PLACEMENTS)
    up = number_vector(t.up, 3)
    if up is None or math.sqrt(sum(x * x for x in up)) < 1e-9:
        check.fail(f"target.up must be a non-zero vector [x, y, z], got {show(t.up)}")
    t.up = up
    elevation = number_vector(t.elevation, 2)
    if elevation is None or not -90 <= elevation[0] <= elevation[1] <= 90:
        check.fail(f"target.elevation must be [low, high] in degrees, -90 <= low <= high <= 90, "
                   f"got {show(t.elevation)}")
    t.elevation = elevation
    if t.distance is not None:
        check.number("target.distance", t.distance, 0, MAX_DISTANCE, lo_open=True,
                     what=f"a distance in bounding radii in (0, {MAX_DISTANCE:g}] (leave it out to frame "
                          "the object)")


def _resolution(value, check: _Checker) -> list:
    """``128`` or ``[width, height]`` as [width, height]."""
    sides = [value, value] if is_integer(value) else value
    if not (isinstance(sides, (list, tuple)) and len(sides) == 2
            and all(is_integer(r) and MIN_RESOLUTION <= r <= MAX_RESOLUTION for r in sides)):
        check.fail(f"target.resolution must be an integer >= {MIN_RESOLUTION} or [width, height], each side in "
                   f"[{MIN_RESOLUTION}, {MAX_RESOLUTION}], got {show(value)}")
    return [int(r) for r in sides]


def _short(name: str) -> str:
    """The parameter a config name stands for: ``obj.bsdf.roughness.data`` -> ``roughness``."""
    parts = name.split(".")
    if len(parts) > 1 and parts[-1] in ("data", "value"):
        parts = parts[:-1]
    return parts[-1]


def _check_fit(f: FitSettings, synthetic: bool, check: _Checker):
    if (not isinstance(f.params, (list, tuple)) or not f.params
            or not all(isinstance(p, str) and p.strip() for p in f.params)):
        check.fail(f"fit.params must be a non-empty list of parameter names, e.g. [\"roughness\"], "
                   f"got {show(f.params)}")
    twice = sorted({p for p in f.params if list(f.params).count(p) > 1})
    if twice:
        check.fail(f"fit.params names {twice[0]!r} twice")
    f.params = list(f.params)
    ranges = _check_ranges(f, check)
    _check_init(f, synthetic, ranges, check)
    for name in ("iterations", "checkpoint_every", "max_skipped"):
        check.integer(f"fit.{name}", getattr(f, name), 1)
    check.integer("fit.spp", f.spp, 1, MAX_SPP)
    check.integer("fit.start_resolution", f.start_resolution, 2, MAX_MAP_RESOLUTION)
    if f.max_resolution != "auto":
        if not is_integer(f.max_resolution) or not 2 <= f.max_resolution <= MAX_MAP_RESOLUTION:
            check.fail(f"fit.max_resolution must be \"auto\" or an integer in [2, {MAX_MAP_RESOLUTION}], "
                       f"got {show(f.max_resolution)}")
    if f.metric_resolution is not None:
        check.integer("fit.metric_resolution", f.metric_resolution, 2, MAX_MAP_RESOLUTION)
    if f.seconds is not None:
        check.number("fit.seconds", f.seconds, 0, lo_open=True, what="a positive number of seconds")
    check.integer("fit.views_per_step", f.views_per_step, 0, MAX_VIEWS)
    for name in ("lr", "constant_lr"):
        rate = check.number(f"fit.{name}", getattr(f, name), 0, lo_open=True)
        if rate > MAX_RATE:
            check.fail(f"fit.{name} must be at most {MAX_RATE:g} (latent units; a sigmoid spans about 10), "
                       f"got {show(rate)}")
    check.number("fit.pixels_per_texel", f.pixels_per_texel, 0, lo_open=True)
    check.number("fit.divergence_factor", f.divergence_factor, 1, lo_open=True,
                 what="a number > 1 (times the best loss)")
    check.number("fit.averaging", f.averaging, 0, 1, hi_open=True)
    check.number("fit.detail_decay", f.detail_decay, 0, 20)
    check.number("fit.detail_release", f.detail_release, 0, 0.5,
                 what="a share of the budget in [0, 0.5] (0: the decay stays on to the end)")
    # Adam divides by 1 - beta**t: beta = 1 would divide by zero.
    check.number("fit.beta1", f.beta1, 0, 1, hi_open=True)
    check.number("fit.beta2", f.beta2, 0, 1, lo_open=True, hi_open=True)
    for name in ("final_lr_fraction", "nan_lr_factor"):
        check.number(f"fit.{name}", getattr(f, name), 0, 1, lo_open=True)
    check.integer("fit.seed", f.seed, 0, MAX_SEED)
    for name, options in (("loss", LOSSES), ("mapping", MAPPINGS), ("schedule", SCHEDULES),
                          ("representation", REPRESENTATIONS)):
        check.choice(f"fit.{name}", getattr(f, name), options)
    check.flag("fit.progress", f.progress)
    check.flag("fit.islands", f.islands)
    check.flag("fit.analysis", f.analysis)
    check.flag("fit.colour_start", f.colour_start)


def _check_ranges(f: FitSettings, check: _Checker) -> dict:
    """``fit.ranges``: [lo, hi] per fitted parameter; returns them by short name."""
    if not isinstance(f.ranges, dict):
        check.fail(f"fit.ranges must be a table, e.g. {{shininess = [1, 500]}}, got {show(f.ranges)}")
    fitted = {_short(p) for p in f.params}
    by_short = {}
    for name, value in f.ranges.items():
        key = f"fit.ranges.{name}"
        bounds = number_vector(value, 2)
        if bounds is None or not bounds[0] < bounds[1]:
            check.fail(f"{key} must be [lo, hi], two numbers with lo < hi, got {show(value)}")
        if _short(str(name)) not in fitted:
            check.fail(f"{key}: no parameter in fit.params is {name!r}{suggest(name, f.params)}; "
                       "a range applies to a fitted parameter")
        by_short[_short(str(name))] = bounds
    return by_short


def _check_init(f: FitSettings, synthetic: bool, ranges: dict, check: _Checker):
    """``fit.init``: a number, one or three numbers (RGB), or "truth", per parameter."""
    if not isinstance(f.init, dict):
        check.fail(f"fit.init must be a table, e.g. {{roughness = 0.5, metallic = \"truth\"}}, got {show(f.init)}")
    for name, value in f.init.items():
        key = f"fit.init.{name}"
        if not isinstance(name, str) or not name.strip():
            check.fail(f"fit.init: parameter names must be non-empty strings, got {show(name)}")
        if isinstance(value, str) and value == "truth":
            if not synthetic:
                check.fail(f"{key} = \"truth\" needs synthetic targets (the truth is unknown)")
            continue
        values = [value] if is_number(value) else value
        if not (isinstance(values, (list, tuple)) and len(values) in (1, 3) and all(is_finite(v) for v in values)):
            check.fail(f"{key} must be a number, a list of 1 or 3 numbers (RGB) or \"truth\", got {show(value)}"
                       + (suggest(value, ["truth"]) if isinstance(value, str) else ""))
        bounds = ranges.get(_short(name))
        if bounds is not None and not all(bounds[0] <= v <= bounds[1] for v in values):
            check.fail(f"{key} = {show(value)} lies outside fit.ranges.{_short(name)} = {show(bounds)}")


def validate(config: FitConfig, path=None, given_target_keys=None) -> FitConfig:
    """Check every field; raise ``ConfigError`` naming the first bad one.

    ``given_target_keys``: the keys the [target] table set (known when read from a file): with
    ``synthetic = false`` a key that only places synthetic cameras is refused rather than ignored.
    """
    check = _Checker(path)
    for table, obj in (("scene", config.scene), ("target", config.target), ("fit", config.fit)):
        for f in fields(obj):
            if f.name == "scene_dict":
                continue
            for key, value in non_finite_entries(getattr(obj, f.name), f"{table}.{f.name}"):
                check.fail(f"{key} must be a finite number, got {show(value)}")
    _check_scene(config.scene, check)
    _check_target(config.target, check)
    if not config.target.synthetic:
        ignored = [k for k in _SYNTHETIC_ONLY if k in (given_target_keys or ())]
        if ignored:
            check.fail(f"target.{ignored[0]} has no effect with synthetic = false (the cameras.json gives the "
                       "views); remove it")
    _check_fit(config.fit, config.target.synthetic, check)
    return config


# ---------------------------------------------------------------- reading
def _fill(cls, table, where: str, path):
    """Build dataclass ``cls`` from a TOML table, refusing unknown and removed keys."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table, got {show(table)}", path)
    known = {f.name: f for f in fields(cls) if f.name != "scene_dict"}
    for key in table:
        if where == "fit" and key in REMOVED:
            raise ConfigError(f"fit.{key} was removed: {REMOVED[key]}; delete the line", path)
        if key not in known:
            raise ConfigError(f"[{where}] has no key {show(key)}{suggest(key, known)}; known keys: "
                              f"{', '.join(known)}", path)
    return cls(**table)


def config_from_dict(data: dict, base_dir=None, path=None) -> FitConfig:
    """Build and check a ``FitConfig`` from a dict shaped like the TOML file."""
    if not isinstance(data, dict):
        raise ConfigError("a config must be a table", path)
    unknown = sorted((str(k) for k in set(data) - {"scene", "target", "fit"}))
    if unknown:
        raise ConfigError(f"unknown table [{unknown[0]}]{suggest(unknown[0], ['scene', 'target', 'fit'])}; "
                          "a config has [scene], [target] and [fit]", path)
    if "scene" not in data:
        raise ConfigError("missing table [scene] (gltf = \"model.glb\" or preset = \"pbr_spheres\")", path)
    if "fit" not in data:
        raise ConfigError("missing table [fit] (at least params = [\"roughness\"])", path)
    scene_table = dict(data["scene"]) if isinstance(data["scene"], dict) else data["scene"]
    scene_dict = scene_table.pop("scene_dict", None) if isinstance(scene_table, dict) else None
    scene = _fill(SceneConfig, scene_table, "scene", path)
    scene.scene_dict = scene_dict
    target_table = data.get("target", {})
    config = FitConfig(scene=scene,
                       target=_fill(TargetConfig, target_table, "target", path),
                       fit=_fill(FitSettings, data["fit"], "fit", path),
                       base_dir=Path(base_dir) if base_dir is not None else Path.cwd(),
                       source=str(path) if path is not None else None)
    return validate(config, path, given_target_keys=set(target_table))


def load_config(path) -> FitConfig:
    """Read a TOML fit configuration; relative paths in it resolve against its folder."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as error:
        raise ConfigError(f"cannot read the config ({error.strerror or error})", path) from None
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError("the config is not UTF-8 text", path) from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"invalid TOML: {' '.join(str(error).split())}", path) from None
    return config_from_dict(data, base_dir=path.resolve().parent, path=path)


def to_dict(config: FitConfig) -> dict:
    """The config as plain data (for the report and for checking a resumed fit matches)."""
    def table(obj):
        return {f.name: getattr(obj, f.name) for f in fields(obj) if f.name != "scene_dict"}
    return {"scene": table(config.scene), "target": table(config.target), "fit": table(config.fit)}


__all__ = ["ConfigError", "FitConfig", "SceneConfig", "TargetConfig", "FitSettings", "load_config",
           "config_from_dict", "validate", "to_dict", "LOSSES", "MAPPINGS", "SCHEDULES", "REPRESENTATIONS",
           "PLACEMENTS", "REMOVED", "MAX_VIEWS", "MIN_RESOLUTION", "MAX_RESOLUTION", "MAX_TARGET_PIXELS",
           "MAX_SPP", "MAX_MAP_RESOLUTION", "MAX_PATH_DEPTH", "MAX_DISTANCE", "MAX_ENVIRONMENT_SCALE",
           "MAX_RATE", "MAX_SEED"]
