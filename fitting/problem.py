"""The fitting problem: the scene, the fitted parameters, the views and their targets, and what the views see.

``Problem.build(config)`` does everything a fit needs before its first step and
touches no file but its inputs (so a config that fails here leaves an output
folder as it was):

1. load the scene (``fitting.views``) and find the named parameters
   (``fitting.params``), holding the ones ``init`` names but does not fit;
2. place the cameras and render the synthetic targets, or read the
   ``cameras.json`` and images of real ones (or the cached targets of a
   resumed fit);
3. splat the views' pixel hits onto each map (coverage), choose each map's
   ladder (the finest level the views constrain) and the metric grid.

The tutorial baseline (``fitting/baseline.py``) fits the same ``Problem``, so
both are compared on one scene, one set of targets and one metric.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

import drjit as dr
import mitsuba as mi

from .config import ConfigError, FitConfig
from .islands import atlas_for, mesh_uv_triangles, triangle_islands
from .metrics import IslandGrid, grid_rmse, map_rmse, resolved_mask
from .params import FittedParam, build_params, check_start_values, fittable_keys, resolve
from .resample import choose_finest, ladder, level_shape, resize
from .views import (load_scene, load_targets, place_cameras, render_targets, shapes_for_key, splat_counts,
                    uv_observations)


#: Ladder levels the fit goes beyond the finest level the views resolve (``max_resolution = "auto"``: the
#: ``pixels_per_texel`` rule's), which stays the metric grid; the model selection offers the coarser levels, so the
#: views judge whether they support the finer one. 0: the ladder stops where the views' resolution does. Read at each
#: build, so that an experiment can change it (``benchmarks/corpus.py --set``). Measured at 1 on the corpus: better by
#: more than 0.005 on 9 of 28 map rows (the metalness sphere 0.114 -> 0.094), worse on 8 (the joint fits, the
#: fragmented atlas, two targets missed there): docs/fitting.md, "One ladder level more than the views' resolution".
LEVELS_BEYOND_VIEWS = 0


def _tensor(image) -> "mi.TensorXf":
    return mi.TensorXf(np.ascontiguousarray(np.asarray(image)[..., :3], np.float32))


def targets_digest(images: list) -> str:
    """A hash of the target images (a resumed fit must compare against the very images it started with)."""
    h = hashlib.sha256()
    for image in images:
        a = np.ascontiguousarray(image, np.float32)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]


def uv_island_counts(config: FitConfig) -> dict[str, int]:
    """Per fitted texture of ``config`` (by the name a report gives it): how many UV islands the meshes that carry
    it form, from the scene alone (nothing is rendered). 1 for a single island, a primitive or meshes without
    UVs: a map that ``fit.islands`` leaves to the plain resampling (``atlas_for``), fitted alike with it on or off.
    Islands are counted from the triangles, so one too small to hold a texel still counts (an upper bound on the
    report's ``uv_islands``)."""
    scene = load_scene(config)
    counts = {}
    for fp in build_params(config.fit, mi.traverse(scene), config.source):
        if fp.value_type == "tensor":
            islands = triangle_islands(mesh_uv_triangles(shapes_for_key(scene, fp.key)))
            counts[fp.name] = max(counts.get(fp.name, 1), len(np.unique(islands)))
    return counts


@dataclass
class Problem:
    config: FitConfig
    scene: object
    params: object  # mi.SceneParameters
    fitted: list  # FittedParam
    sensors: list
    targets: list  # numpy (H, W, 3), linear
    held_sensors: list = field(default_factory=list)
    held_targets: list = field(default_factory=list)

    def __post_init__(self):
        self.target_tensors = [_tensor(t) for t in self.targets]
        self.held_tensors = [_tensor(t) for t in self.held_targets]
        self.digest = targets_digest(self.targets + self.held_targets)

    # -------------------------------------------------------------- building
    @classmethod
    def build(cls, config: FitConfig, cached_targets: tuple | None = None) -> "Problem":
        """The problem for ``config``; ``cached_targets`` = (targets, held targets) of a resumed fit."""
        settings = config.fit
        scene = load_scene(config)
        params = mi.traverse(scene)
        fitted = build_params(settings, params, config.source)
        check_start_values(settings, fitted, config.source)
        _hold_init_values(settings, params, fitted, config.source)
        t = config.target
        if t.synthetic:
            sensors, held_sensors = place_cameras(scene, [fp.key for fp in fitted], t)
            if cached_targets is not None:
                targets, held_targets = cached_targets
            else:
                targets = render_targets(scene, sensors, t.spp, settings.seed)
                held_targets = render_targets(scene, held_sensors, t.spp, settings.seed + 1)
        else:
            for fp in fitted:
                fp.truth = None  # the truth of photographs is unknown
            sensors, targets, held_sensors, held_targets = load_targets(config)
        problem = cls(config, scene, params, fitted, sensors, list(targets), held_sensors, list(held_targets))
        problem._observe()
        return problem

    def _observe(self):
        """Coverage, ladder and metric grid of every map, from the fitted views' pixel hits."""
        settings = self.config.fit
        uv_by_shapes, texture_islands = {}, {}
        for fp in self.fitted:
            shapes = shapes_for_key(self.scene, fp.key)
            ids = tuple(sorted(s.id() for s in shapes))
            if ids not in uv_by_shapes:
                uv_by_shapes[ids] = uv_observations(self.scene, self.sensors, shapes)
            uv = uv_by_shapes[ids]
            if fp.value_type != "tensor":
                continue  # a scene constant: one value, seen by every pixel that sees the shape
            # A texture fitted as a constant still gets a metric grid: it is scored against every texel.
            if settings.max_resolution == "auto":
                need = settings.pixels_per_texel / fp.declaration.signal_weight
                resolved = choose_finest(lambda shape: splat_counts(uv, shape), fp.full_shape,
                                         settings.start_resolution, need)
                finest = min(resolved * 2 ** LEVELS_BEYOND_VIEWS, max(fp.full_shape[:2]))
            else:
                finest = resolved = min(int(settings.max_resolution), max(fp.full_shape[:2]))
            fp.levels = ladder(settings.start_resolution, finest)
            if fp.kind == "map" and settings.islands:
                fp.islands = atlas_for(shapes, level_shape(fp.levels[-1], fp.full_shape))
            fp.metric_shape = level_shape(settings.metric_resolution or resolved, fp.full_shape)
            fp.coverage = splat_counts(uv, level_shape(fp.levels[-1], fp.full_shape))
            fp.metric_coverage = splat_counts(uv, fp.metric_shape)
            texture = (ids, tuple(fp.full_shape[:2]))
            if texture not in texture_islands:
                atlas = atlas_for(shapes, fp.full_shape[:2])
                texture_islands[texture] = None if atlas is None else atlas.fine_labels
            if texture_islands[texture] is not None:
                # The metric is the scene's: scored within islands whether or not the fit resamples within them.
                fp.metric_islands = IslandGrid(texture_islands[texture], fp.metric_shape)
                fp.metric_coverage = np.where(fp.metric_islands.surface, fp.metric_coverage, 0.0)
            if fp.truth is None:
                fp.truth_metric = None
            elif fp.metric_islands is not None:
                truth = np.asarray(fp.truth, np.float64)
                fp.truth_metric = fp.metric_islands.mean(truth.reshape(*truth.shape[:2], -1))
            else:
                fp.truth_metric = resize(fp.truth, fp.metric_shape)
            fp.seen_fraction = float(np.mean(fp.metric_coverage > 0))
            fp.resolved = resolved_mask(fp.metric_coverage)
            fp.resolved_fraction = float(np.mean(fp.resolved))

    # -------------------------------------------------------------- the scene
    def start_value(self, fp: FittedParam) -> np.ndarray:
        """``init`` (a value, or the truth), else the middle of the range, at level 0."""
        init = self.config.fit.init.get(fp.name, self.config.fit.init.get(fp.key))
        if init == "truth":
            return fp.start_value(fp.truth, 0)
        if init is not None:
            return fp.start_value(init, 0)
        return fp.start_value(0.5 * (fp.mapping.lo + fp.mapping.hi), 0)

    def put(self, values: dict, widths: dict | None = None):
        """Set scene values {key: Dr.Jit value}; maps' companions follow their widths {key: texels}, or the
        width of the map put (a coarse level of an atlas is put at the finest level's width)."""
        for fp in self.fitted:
            if fp.key in values:
                self.params[fp.key] = values[fp.key]
            if fp.companion_key and widths and fp.key in widths:
                width = widths[fp.key]
                if fp.islands is not None and fp.key in values:
                    width = int(values[fp.key].shape[1])
                self.params[fp.companion_key] = mi.Float(fp.companion_value(width))
        self.params.update()

    def put_physical(self, physical: dict, track=()) -> dict:
        """Set numpy physical values {key: array}: the answer, for the final renders. The keys in ``track`` go in
        as gradient-tracking leaves, returned {key: leaf}; the rest carry no gradients."""
        values, widths, leaves = {}, {}, {}
        for fp in self.fitted:
            if fp.key in physical:
                array = np.asarray(physical[fp.key], np.float32)
                tensor = mi.TensorXf(np.ascontiguousarray(array))
                if fp.key in track:
                    dr.enable_grad(tensor)
                    leaves[fp.key] = tensor
                values[fp.key] = fp.render_value(tensor)
                if fp.kind == "map":
                    widths[fp.key] = array.shape[1]  # put() takes an atlas map's width from its value
        self.put(values, widths)
        return leaves

    def render(self, sensor, spp: int, seed: int) -> np.ndarray:
        return np.asarray(mi.render(self.scene, self.params, sensor=sensor, spp=spp, seed=seed).numpy())

    # -------------------------------------------------------------- metrics
    def map_errors(self, answers: dict, resolved: bool = False) -> dict:
        """RMSE over seen (or resolved) texels of each answer {key: physical} against the truth, on the fixed
        metric grid (a constant is compared with every texel of the truth, never with the truth's mean)."""
        errors = {}
        for fp in self.fitted:
            if fp.truth is None or fp.key not in answers:
                continue
            if resolved and (fp.resolved is None or not fp.resolved.any()):
                continue
            value = np.asarray(answers[fp.key], np.float64)
            if fp.metric_shape is None:  # a scene constant against its true value
                r = map_rmse(value, fp.truth)
            else:  # on the grid as every score reads it: a constant fills every texel, an atlas is read within islands
                mask = fp.resolved if resolved else fp.metric_coverage > 0
                r = grid_rmse(fp.on_metric_grid(value), fp.truth_metric, mask, fp.offset_invariant)
            errors[fp.name] = r["rmse"]
        return errors

    def held_out_loss(self, loss_fn, spp: int = 8) -> float:
        """The loss of the scene as it is on the held-out views, with fixed seeds (common random numbers)."""
        total = 0.0
        for i, sensor in enumerate(self.held_sensors):
            image = mi.render(self.scene, self.params, sensor=sensor, spp=spp, seed=90_001 + 31 * i)
            total += float(loss_fn(image, self.held_tensors[i]).numpy().ravel()[0])
        return total / max(len(self.held_sensors), 1)


def _hold_init_values(settings, params, fitted, source):
    """Parameters named in ``init`` but not fitted are held at that value (or the truth, as they are)."""
    fitted_keys = {fp.key for fp in fitted}
    fitted_names = {fp.name for fp in fitted}
    fittable = fittable_keys(params)
    for name, value in settings.init.items():
        if name in fitted_names or value == "truth":
            continue
        for key in resolve(name, fittable, f"fit.init.{name}", source):
            if key in fitted_keys:
                continue
            declared = fittable[key][1]
            arr = np.asarray(value, np.float64)
            if arr.size == 0 or np.any(arr < declared.lo) or np.any(arr > declared.hi) or not np.all(np.isfinite(arr)):
                raise ConfigError(f"fit.init.{name} = {value!r} lies outside its range "
                                  f"[{declared.lo:g}, {declared.hi:g}]", source)
            current = params[key]
            if isinstance(current, mi.TensorXf):
                shape = current.shape
                params[key] = mi.TensorXf(np.broadcast_to(np.resize(arr.astype(np.float32), shape[-1]), shape).copy())
            elif isinstance(current, mi.Color3f):
                c = np.resize(arr.astype(np.float32), 3)
                params[key] = mi.Color3f(*[float(x) for x in c])
            else:
                params[key] = mi.Float(float(arr.ravel()[0]))
    params.update()


__all__ = ["Problem", "targets_digest"]
