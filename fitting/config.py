"""The fit's configuration: dataclasses read from a TOML file (``tomllib``).

A config has three tables, ``[scene]``, ``[target]`` and ``[fit]``; every key
but the scene source has a default. ``load_config(path)`` reads and checks
it; every mistake raises ``ConfigError`` whose message names the file, the
table, the key and what is wrong ("fit.lr must be a positive number, got -1").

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
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path


class ConfigError(ValueError):
    """A user error in a fit configuration: one line naming the file and the problem."""

    def __init__(self, problem: str, path=None):
        self.path = path
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


LOSSES = ("l2", "l1", "relative", "tonemapped")
REGULARIZERS = ("none", "tv", "smooth")
MAPPINGS = ("auto", "sigmoid", "clamp")
SCHEDULES = ("constant", "cosine", "step")
OPTIMIZERS = ("adam",)
PLACEMENTS = ("sphere", "upper", "ring")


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


@dataclass
class FitSettings:
    params: list = field(default_factory=list)
    #: Per parameter: a number (or RGB list) to start from, or ``"truth"``. Parameters not fitted but named
    #: here are held at that value; those not named keep the scene's value.
    init: dict = field(default_factory=dict)
    #: Physical range per parameter, e.g. {shininess = [1, 500]} (defaults: fitting.params.DEFAULT_RANGES).
    ranges: dict = field(default_factory=dict)
    iterations: int = 300
    #: Optional time budget in seconds; the fit stops when it is spent (the schedule then follows the clock).
    seconds: float | None = None
    spp: int = 8
    #: Views rendered per step (0: all the fitted views).
    views_per_step: int = 1
    #: Render every fitted view in each step, side by side in one ``batch`` sensor (one render call), with
    #: ``spp`` samples per pixel; ``views_per_step`` is then unused.
    batch_views: bool = False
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
    #: How the budget is shared along the ladder: "half" (the finest level gets the second half, the
    #: coarser ones share the first) or "texels" (in proportion to each level's texel count). Measured in
    #: one benchmark run, "texels" did not pay: WaterBottle 0.060 / 0.165 against 0.051 / 0.121, metalness
    #: 0.113 against 0.111 (docs/fitting.md).
    ladder_split: str = "half"
    max_resolution: int | str = "auto"
    #: For max_resolution = "auto": at least this many pixel observations per seen texel, on average.
    pixels_per_texel: float = 6.0
    #: Off by default: measured, a TV weight that fills unseen texels also flattens the weakly lit ones
    #: (whose data gradient is tiny), see docs/fitting.md.
    regularizer: str = "none"
    reg_weight: float = 0.002
    #: Sobolev preconditioning of map steps (fitting/precondition.py): lambda in texels² of the current
    #: level (0: off); the optimiser steps u with latent = (I + lambda L)^-1 u.
    smoothing: float = 0.0
    #: Adam's second moment per texel ("texel") or one for the whole map ("map", as Nicolet et al.'s
    #: uniform Adam: keeps the relative sizes of a preconditioned step).
    adam_normalise: str = "texel"
    optimizer: str = "adam"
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
    #: Model selection: "held_out" renders the estimate on the held-out views every ``select_every`` steps
    #: (fixed seeds) and answers with the one that explained them best; "last" (default) answers with the
    #: last estimate. Measured: held-out selection helped once in three runs (docs/fitting.md).
    select: str = "last"
    select_every: int = 25
    beta1: float = 0.8
    beta2: float = 0.99
    seed: int = 0
    checkpoint_every: int = 25
    #: Guards: factor on the rate after a non-finite step; consecutive skips before giving up;
    #: stop when the smoothed loss exceeds ``divergence_factor`` times its best.
    nan_lr_factor: float = 0.5
    max_skipped: int = 8
    divergence_factor: float = 20.0
    #: Resolution at which map errors are measured (None: the finest fitted resolution).
    metric_resolution: int | None = None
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


def _suggest(name, options):
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _fill(cls, table: dict, where: str, path):
    """Build dataclass ``cls`` from a TOML table, checking names and types."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table, got {type(table).__name__}", path)
    known = {f.name: f for f in fields(cls) if f.name != "scene_dict"}
    values = {}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"[{where}] has no key {key!r}{_suggest(key, known)}; known keys: "
                              f"{', '.join(known)}", path)
        values[key] = value
    obj = cls(**values)
    return obj


def _check_type(value, kinds, name, path, what):
    if isinstance(value, bool) and bool not in kinds:
        raise ConfigError(f"{name} must be {what}, got {value!r}", path)
    if not isinstance(value, kinds):
        raise ConfigError(f"{name} must be {what}, got {value!r}", path)


def validate(config: FitConfig, path=None) -> FitConfig:
    """Check every field; raise ``ConfigError`` naming the first bad one."""
    s, t, f = config.scene, config.target, config.fit
    sources = [n for n in ("gltf", "preset") if getattr(s, n)] + (["scene_dict"] if s.scene_dict else [])
    if len(sources) != 1:
        raise ConfigError("[scene] needs exactly one of 'gltf' (a model file) or 'preset' (a preset name)"
                          + (f", got {' and '.join(sources)}" if sources else ""), path)
    if not isinstance(s.options, dict):
        raise ConfigError("scene.options must be a table", path)
    _check_type(s.environment_scale, (int, float), "scene.environment_scale", path, "a number")
    if not isinstance(s.lights, list) or not all(isinstance(x, dict) and "type" in x for x in s.lights):
        raise ConfigError("scene.lights must be a list of emitter tables, each with a 'type'", path)
    _check_type(s.max_depth, (int,), "scene.max_depth", path, "an integer")
    if s.max_depth < 2:
        raise ConfigError(f"scene.max_depth must be at least 2 (direct light), got {s.max_depth}", path)

    _check_type(t.synthetic, (bool,), "target.synthetic", path, "true or false")
    if not t.synthetic and not t.images:
        raise ConfigError("target.synthetic = false needs target.images (a folder with the images and "
                          "a cameras.json)", path)
    for name in ("views", "spp"):
        value = getattr(t, name)
        _check_type(value, (int,), f"target.{name}", path, "a positive integer")
        if value < 1:
            raise ConfigError(f"target.{name} must be a positive integer, got {value}", path)
    _check_type(t.held_out, (int,), "target.held_out", path, "an integer >= 0")
    if t.held_out < 0:
        raise ConfigError(f"target.held_out must be >= 0, got {t.held_out}", path)
    res = t.resolution
    if isinstance(res, int) and not isinstance(res, bool):
        res = [res, res]
    if not (isinstance(res, list) and len(res) == 2 and all(isinstance(r, int) and r >= 8 for r in res)):
        raise ConfigError(f"target.resolution must be an integer >= 8 or [width, height], got {t.resolution!r}",
                          path)
    t.resolution = res
    if t.placement not in PLACEMENTS:
        raise ConfigError(f"target.placement must be one of {', '.join(PLACEMENTS)}, got {t.placement!r}", path)
    _check_type(t.fov, (int, float), "target.fov", path, "a number of degrees")
    if not 1 <= t.fov <= 170:
        raise ConfigError(f"target.fov must lie in [1, 170] degrees, got {t.fov}", path)

    if not isinstance(f.params, list) or not f.params or not all(isinstance(p, str) for p in f.params):
        raise ConfigError("fit.params must be a non-empty list of parameter names, e.g. [\"roughness\"]", path)
    if not isinstance(f.ranges, dict) or not all(
            isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v) and v[0] < v[1]
            for v in f.ranges.values()):
        raise ConfigError("fit.ranges must map names to [lo, hi] with lo < hi, e.g. {shininess = [1, 500]}", path)
    if not isinstance(f.init, dict):
        raise ConfigError("fit.init must be a table, e.g. {roughness = 0.5, metallic = \"truth\"}", path)
    for name, value in f.init.items():
        ok = (value == "truth" or (isinstance(value, (int, float)) and not isinstance(value, bool))
              or (isinstance(value, list) and all(isinstance(v, (int, float)) for v in value)))
        if not ok:
            raise ConfigError(f"fit.init.{name} must be a number, a list of numbers or \"truth\", got {value!r}",
                              path)
        if value == "truth" and not t.synthetic:
            raise ConfigError(f"fit.init.{name} = \"truth\" needs synthetic targets (the truth is unknown)", path)
    for name in ("iterations", "spp", "start_resolution", "checkpoint_every", "max_skipped", "select_every"):
        value = getattr(f, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"fit.{name} must be a positive integer, got {value!r}", path)
    _check_type(f.batch_views, (bool,), "fit.batch_views", path, "true or false")
    if isinstance(f.views_per_step, bool) or not isinstance(f.views_per_step, int) or f.views_per_step < 0:
        raise ConfigError(f"fit.views_per_step must be an integer >= 0 (0: all views), got {f.views_per_step!r}",
                          path)
    for name in ("lr", "constant_lr", "pixels_per_texel", "divergence_factor"):
        value = getattr(f, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
            raise ConfigError(f"fit.{name} must be a positive number, got {value!r}", path)
    for name in ("reg_weight", "smoothing"):
        value = getattr(f, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
            raise ConfigError(f"fit.{name} must be a number >= 0, got {value!r}", path)
    if isinstance(f.averaging, bool) or not isinstance(f.averaging, (int, float)) or not 0 <= f.averaging < 1:
        raise ConfigError(f"fit.averaging must lie in [0, 1), got {f.averaging!r}", path)
    for name in ("beta1", "beta2", "final_lr_fraction", "nan_lr_factor"):
        value = getattr(f, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= 1:
            raise ConfigError(f"fit.{name} must lie in (0, 1], got {value!r}", path)
    if f.seconds is not None and (not isinstance(f.seconds, (int, float)) or f.seconds <= 0):
        raise ConfigError(f"fit.seconds must be a positive number of seconds, got {f.seconds!r}", path)
    for name, options in (("loss", LOSSES), ("regularizer", REGULARIZERS), ("mapping", MAPPINGS),
                          ("schedule", SCHEDULES), ("optimizer", OPTIMIZERS), ("select", ("held_out", "last")),
                          ("representation", ("auto", "map", "constant")), ("ladder_split", ("texels", "half")),
                          ("adam_normalise", ("texel", "map"))):
        value = getattr(f, name)
        if value not in options:
            raise ConfigError(f"fit.{name} must be one of {', '.join(options)}, got {value!r}"
                              f"{_suggest(str(value), options)}", path)
    if f.max_resolution != "auto" and (isinstance(f.max_resolution, bool) or not isinstance(f.max_resolution, int)
                                        or f.max_resolution < 2):
        raise ConfigError(f"fit.max_resolution must be \"auto\" or an integer >= 2, got {f.max_resolution!r}", path)
    if f.metric_resolution is not None and (not isinstance(f.metric_resolution, int) or f.metric_resolution < 2):
        raise ConfigError(f"fit.metric_resolution must be an integer >= 2, got {f.metric_resolution!r}", path)
    if f.start_resolution < 2:
        raise ConfigError(f"fit.start_resolution must be at least 2, got {f.start_resolution}", path)
    return config


def config_from_dict(data: dict, base_dir=None, path=None) -> FitConfig:
    """Build and check a ``FitConfig`` from a dict shaped like the TOML file."""
    if not isinstance(data, dict):
        raise ConfigError("a config must be a table", path)
    unknown = sorted(set(data) - {"scene", "target", "fit"})
    if unknown:
        raise ConfigError(f"unknown table [{unknown[0]}]{_suggest(unknown[0], ['scene', 'target', 'fit'])}; "
                          "a config has [scene], [target] and [fit]", path)
    if "scene" not in data:
        raise ConfigError("missing table [scene] (gltf = \"model.glb\" or preset = \"pbr_spheres\")", path)
    if "fit" not in data:
        raise ConfigError("missing table [fit] (at least params = [\"roughness\"])", path)
    scene_table = dict(data["scene"]) if isinstance(data["scene"], dict) else data["scene"]
    scene_dict = scene_table.pop("scene_dict", None) if isinstance(scene_table, dict) else None
    scene = _fill(SceneConfig, scene_table, "scene", path)
    scene.scene_dict = scene_dict
    config = FitConfig(scene=scene,
                       target=_fill(TargetConfig, data.get("target", {}), "target", path),
                       fit=_fill(FitSettings, data["fit"], "fit", path),
                       base_dir=Path(base_dir) if base_dir is not None else Path.cwd(),
                       source=str(path) if path is not None else None)
    return validate(config, path)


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
        raise ConfigError(f"invalid TOML: {error}", path) from None
    return config_from_dict(data, base_dir=path.resolve().parent, path=path)


def to_dict(config: FitConfig) -> dict:
    """The config as plain data (for the report and for checking a resumed fit matches)."""
    def table(obj):
        return {f.name: getattr(obj, f.name) for f in fields(obj) if f.name != "scene_dict"}
    return {"scene": table(config.scene), "target": table(config.target), "fit": table(config.fit)}


__all__ = ["ConfigError", "FitConfig", "SceneConfig", "TargetConfig", "FitSettings", "load_config",
           "config_from_dict", "validate", "to_dict", "LOSSES", "REGULARIZERS"]

