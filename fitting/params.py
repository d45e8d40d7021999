"""What is fitted: the scene parameters a config names, described by the plugins that declare them.

A scene key such as ``ball.bsdf.roughness.data`` belongs to a texture whose
parent is the ``gltf_pbr`` plugin; that plugin's ``FITTABLE`` table
(``materials/fittable.py``) says what ``roughness`` is: its physical range,
colour or scalar, whether only its differences are seen (a height), how
strongly it shows in an image, and which sibling must follow a map's
resolution (``bump``'s ``scale``). The fitter reads only that table, so a new
plugin that declares one is fittable without a change here.

``build_params`` turns the config's names into ``FittedParam`` objects: a
*map* (texture data, fitted on a coarse-to-fine ladder) or a *constant* (one
value per channel). A ``FittedParam`` describes the parameter; the values
being optimised live in ``fitting.latents.Latents``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from materials.fittable import Fittable, lookup

from .config import ConfigError
from .mappings import Mapping, make_mapping
from .resample import level_shape, resize

#: The last key segment of a texture's own parameter (``roughness.data``, ``base_color.value``).
_TEXTURE_LEAVES = ("data", "value")


# ---------------------------------------------------------------- discovery
def declaration_of(params, key: str) -> tuple[str, Fittable] | None:
    """(declared name, declaration) of scene parameter ``key``, or None where no plugin declares it.

    A texture's ``data``/``value`` belongs to the plugin holding the texture (its parent in the scene
    graph), under the name the plugin gave it; any other key belongs to the object that traversed it.
    """
    import mitsuba as mi

    if params.flags(key) & mi.ParamFlags.NonDifferentiable.value:
        return None
    node = params.properties[key][2]
    parts = key.split(".")
    if isinstance(node, mi.Texture) and len(parts) >= 2 and parts[-1] in _TEXTURE_LEAVES:
        owner = params.hierarchy.get(node, (None, 0))[0]
        name = parts[-2]
    else:
        owner, name = node, parts[-1]
    if owner is None:
        return None
    declared = lookup(owner, name)
    return None if declared is None else (name, declared)


def fittable_keys(params) -> dict[str, tuple[str, Fittable]]:
    """Every scene key a fit may change: {key: (declared name, declaration)}."""
    found = {}
    for key in params.keys():
        entry = declaration_of(params, key)
        if entry is not None:
            found[key] = entry
    return found


def resolve(name: str, fittable: dict, where: str, source=None) -> list[str]:
    """The scene keys a config name stands for: the exact key, or every key whose declared name it is."""
    if name in fittable:
        return [name]
    found = [k for k, (declared, _) in fittable.items() if declared == name]
    if not found:
        names = sorted({declared for declared, _ in fittable.values()})
        raise ConfigError(f"{where}: the scene has no fittable parameter {name!r}; it has: "
                          f"{', '.join(names) or '(none)'}", source)
    return found


# ---------------------------------------------------------------- the fitted parameter
@dataclass
class FittedParam:
    """One scene parameter under optimisation, and what the views say about it (filled by ``Problem``)."""

    name: str  # as the user named it (or the key's stem where one name matched several keys)
    key: str  # the scene parameter
    kind: str  # "map" (texture data) or "constant" (one value per channel)
    channels: int
    value_type: str  # how the scene holds it: "tensor" (bitmap data), "float", "color"
    declaration: Fittable
    mapping: Mapping
    full_shape: tuple  # (H, W, C) of the scene's texture; (C,) for a constant
    truth: np.ndarray | None  # the scene's own value (synthetic targets), physical
    #: Resolution ladder, coarse to fine (maps; [1] for a constant).
    levels: list = field(default_factory=lambda: [1])
    #: Pixel observations per texel at the finest level, and at the metric resolution.
    coverage: np.ndarray | None = None
    metric_shape: tuple | None = None
    metric_coverage: np.ndarray | None = None
    truth_metric: np.ndarray | None = None
    seen_fraction: float = 1.0
    resolved: np.ndarray | None = None  # seen texels the views resolve (metrics.resolved_mask)
    resolved_fraction: float = 1.0
    #: A sibling scene key whose value follows the map's width, and its value at the full width.
    companion_key: str | None = None
    companion_base: float | None = None
    #: The map's UV islands at its finest level (``fitting.islands.IslandAtlas``); None: one island, or none.
    islands: object | None = None
    #: The metric grid's islands (``fitting.metrics.IslandGrid``) where the meshes' UVs form several, whatever
    #: ``fit.islands`` says (the metric is the scene's, not the method's); None: one island, or none.
    metric_islands: object | None = None

    def on_metric_grid(self, answer) -> np.ndarray:
        """(h, w, C) the answer (physical, a map at any level or one value) on the metric grid, as the report
        scores it: a constant fills every texel; on a UV atlas, each grid texel takes its own island's texels
        (``metric_islands``), a coarse ladder level first brought to the finest within islands as the fit renders
        it (``render_value``); elsewhere the plain resampling (``fitting.resample.resize``)."""
        value = np.asarray(answer, np.float64)
        if self.kind == "constant" or value.ndim == 1:
            return np.array(np.broadcast_to(value.ravel()[: self.channels], (*self.metric_shape, self.channels)))
        value = value.reshape(*value.shape[:2], -1)
        if self.metric_islands is not None:
            finest = None if self.islands is None else self.islands.fine_shape
            if finest is not None and (value.shape[0] < finest[0] or value.shape[1] < finest[1]):
                value = self.islands.resize(value, finest)
            return self.metric_islands.answer(value)
        return resize(value, self.metric_shape)

    @property
    def offset_invariant(self) -> bool:
        return self.declaration.offset_invariant

    @property
    def relief(self) -> bool:
        return self.declaration.relief

    @property
    def color(self) -> bool:
        return self.declaration.color

    def shape_at(self, level: int) -> tuple:
        if self.kind == "constant":
            return (self.channels,)
        return (*level_shape(self.levels[level], self.full_shape), self.channels)

    def start_value(self, value, level: int) -> np.ndarray:
        """A physical start array at ``level`` from a scalar, a per-channel list or an array (resampled)."""
        value = np.asarray(value, np.float64)
        target = self.shape_at(level)
        if value.ndim == 0:
            return np.full(target, float(value))
        if value.ndim == 1:
            return np.broadcast_to(np.resize(value, self.channels), target).copy()
        if self.kind == "constant":
            return value.reshape(-1, value.shape[-1]).mean(axis=0)[: self.channels]
        if value.ndim == 2:
            value = value[..., None]
        phys = (resize if self.islands is None else self.islands.resize)(value, target[:2])
        return phys if phys.shape[2] == self.channels else np.resize(phys[..., :1], target)

    def scene_value(self, physical):
        """The Dr.Jit value the scene takes for a physical Dr.Jit tensor (gradients flow through)."""
        import drjit as dr
        import mitsuba as mi

        if self.value_type == "tensor":
            if self.kind == "constant":  # a constant fitted into a texture: a 2 x 2 map of it
                index = dr.arange(mi.UInt32, 4 * self.channels) % self.channels
                return mi.TensorXf(dr.gather(mi.Float, physical.array, index), (2, 2, self.channels))
            return physical
        if self.value_type == "color":
            flat = physical.array
            return mi.Color3f(*[dr.gather(mi.Float, flat, min(i, self.channels - 1)) for i in range(3)])
        return mi.Float(physical.array)

    def render_value(self, physical):
        """``scene_value`` of the map as the fit renders it: a coarse level of a map with several UV islands is
        upsampled to the finest level within its islands (``fitting.islands``), so that the renderer's
        bilinear lookup never blends two islands' texels; any other value as ``scene_value``."""
        if self.islands is not None and self.kind == "map":
            physical = self.islands.to_fine(physical)
        return self.scene_value(physical)

    def companion_value(self, width: int) -> float:
        """The companion's value for this map at ``width`` texels across (e.g. bump's per-texel scale)."""
        return self.companion_base * width / self.full_shape[1]


def _as_numpy(value) -> np.ndarray:
    return np.asarray(value.numpy() if hasattr(value, "numpy") else value, np.float64)


def _range_for(name: str, declared: Fittable, ranges: dict, source) -> tuple[float, float]:
    """The declared physical range, narrowed by the config's ``ranges`` (never widened past it)."""
    if name not in ranges:
        return declared.lo, declared.hi
    lo, hi = (float(v) for v in ranges[name])
    if lo < declared.lo or hi > declared.hi:
        raise ConfigError(f"fit.ranges.{name} = [{lo:g}, {hi:g}] leaves the parameter's physical range "
                          f"[{declared.lo:g}, {declared.hi:g}]", source)
    return lo, hi


def build_params(settings, params, source=None) -> list[FittedParam]:
    """Resolve ``settings.params`` into ``FittedParam`` objects (truth = the scene's current values)."""
    import mitsuba as mi

    fittable = fittable_keys(params)
    known = {declared for declared, _ in fittable.values()} | set(fittable)
    for name in settings.ranges:
        if name not in known:
            raise ConfigError(f"fit.ranges: the scene has no fittable parameter {name!r}", source)
    fitted = []
    for name in settings.params:
        keys = resolve(name, fittable, "fit.params", source)
        for key in keys:
            declared_name, declared = fittable[key]
            lo, hi = _range_for(name if name in settings.ranges else declared_name, declared, settings.ranges,
                                source)
            value = params[key]
            if isinstance(value, mi.TensorXf):
                truth = _as_numpy(value)
                truth = truth[..., None] if truth.ndim == 2 else truth
                kind = "constant" if settings.representation == "constant" else "map"
                channels, value_type, full_shape = truth.shape[2], "tensor", truth.shape
            else:
                if settings.representation == "map":
                    raise ConfigError(f"fit.params: {key} is a constant in this scene; give it a texture to fit "
                                      "a map", source)
                truth = _as_numpy(value).ravel()
                channels, kind, full_shape = truth.size, "constant", (truth.size,)
                value_type = "color" if channels == 3 and isinstance(value, mi.Color3f) else "float"
            display = name if len(keys) == 1 else key.rsplit(".", 1)[0] if key.endswith((".data", ".value")) else key
            mapping = settings.mapping
            if mapping == "auto":
                mapping = "clamp" if declared.offset_invariant else "sigmoid"
            fp = FittedParam(name=display, key=key, kind=kind, channels=channels, value_type=value_type,
                             declaration=declared, mapping=make_mapping(mapping, lo, hi), full_shape=full_shape,
                             truth=truth)
            if declared.companion and kind == "map":
                sibling = key[: -len(f"{declared_name}.data")] + declared.companion
                if sibling in params.keys():
                    fp.companion_key = sibling
                    fp.companion_base = float(_as_numpy(params[sibling]).ravel()[0])
            fitted.append(fp)
    seen = set()
    for fp in fitted:
        if fp.key in seen:
            raise ConfigError(f"fit.params names {fp.key} twice", source)
        seen.add(fp.key)
    return fitted


def check_start_values(settings, fitted: list[FittedParam], source=None):
    """``fit.init`` values must lie in each fitted parameter's range (a start outside it would be clamped
    silently: ``metalness = 5`` pinned a map at 1.0)."""
    for fp in fitted:
        value = settings.init.get(fp.name, settings.init.get(fp.key))
        if value is None or isinstance(value, str):
            continue
        arr = np.asarray(value, np.float64)
        if arr.size not in (1, fp.channels):
            raise ConfigError(f"fit.init.{fp.name} needs 1 or {fp.channels} numbers, got {arr.size}", source)
        lo, hi = fp.mapping.lo, fp.mapping.hi
        if np.any(arr < lo) or np.any(arr > hi) or not np.all(np.isfinite(arr)):
            raise ConfigError(f"fit.init.{fp.name} = {value!r} lies outside its range [{lo:g}, {hi:g}]", source)


def file_name(name: str) -> str:
    """A parameter name made safe as a file name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "param"


def material_of(key: str) -> str:
    """The scene path of the material that holds parameter ``key``: "<bsdf path>.<parameter>.data" -> "<bsdf path>"."""
    return key.rsplit(".", 2)[0]


def surface_of(key: str, keys) -> str:
    """The material of parameter ``key`` as a surface: the outermost of the materials of ``key`` and ``keys`` that
    holds it (a BSDF nested in another, such as the one a bump map wraps, shades its wrapper's surface)."""
    path = material_of(key)
    holders = {material_of(k) for k in keys} | {path}
    return min((p for p in holders if path == p or path.startswith(p + ".")), key=len)


__all__ = ["material_of", "surface_of", "declaration_of", "fittable_keys", "resolve", "FittedParam", "build_params",
           "check_start_values", "file_name"]
