"""The fitting loop: one function, ``fit(config) -> FitResult``, with checkpoints, guards and a progress bar.

One step:

1. Pick the step's views (``views_per_step`` of the fitted views, drawn from a
   generator seeded by (seed, step): a resumed fit draws the same ones).
2. Put each fitted parameter's physical value (mapping of its latent, at its
   current ladder level) into the scene, with gradients enabled.
3. Render each view with ``spp`` samples, forward and backward seeds derived
   from (seed, step, view) and different from each other, so the adjoint's
   noise is independent of the residual's (the L2 gradient stays unbiased);
   accumulate the loss gradient view by view (one view in memory at a time).
4. Add the regulariser's gradient, apply the mapping's chain rule, and take
   an Adam step (numpy; its moments are part of the checkpoint).

Guards: a non-finite loss or gradient skips the step, multiplies the rate
by ``nan_lr_factor`` and is counted; ``max_skipped`` skips in a row, or a
smoothed loss ``divergence_factor`` times above its best, stops the fit with
status ``"diverged"`` and its message, and the best maps so far are kept.

Everything is written as the fit goes (when an output folder is given): the
targets (so a resumed fit compares against the very same images), the maps,
``coverage.exr``, ``report.json``, ``loss.png`` and a checkpoint every
``checkpoint_every`` steps and on Ctrl-C. ``fit(config, out_dir, resume=True)``
continues from the checkpoint; with an iteration budget the result equals an
uninterrupted fit (up to the float summation order of multithreaded renders).
With a ``seconds`` budget the ladder and the rate schedule follow the clock,
so a resumed fit is equivalent but not bit-identical.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import mitsuba as mi
import drjit as dr

from . import losses, precondition, regularizers
from .config import ConfigError, FitConfig, to_dict
from .metrics import map_rmse, psnr, resolved_mask
from .params import (SIGNAL_WEIGHT, FittedParam, build_params, choose_finest, file_name, ladder, level_shape,
                     resize, resolve, short_name)
from .views import (batch_sensor, load_scene, load_targets, place_cameras, render_targets, shapes_for_key,
                    splat_counts, uv_observations)

#: Adam's denominator offset: losses are means over pixels, so per-texel gradients are tiny (1e-7 is common).
ADAM_EPS = 1e-12


@dataclass
class FitResult:
    status: str  # "completed", "interrupted", "diverged"
    message: str
    maps: dict  # name -> physical array at the fitted resolution
    report: dict
    out_dir: Path | None = None
    params: list = field(default_factory=list)  # the FittedParam objects


class FitError(RuntimeError):
    """A fit that cannot start or go on (e.g. resume without a checkpoint); one clear line."""


# ---------------------------------------------------------------- small parts
def schedule(name: str, progress: float, final_fraction: float) -> float:
    """Learning-rate multiplier at ``progress`` in [0, 1]."""
    p = min(max(progress, 0.0), 1.0)
    if name == "constant":
        return 1.0
    if name == "step":
        return 1.0 if p < 0.5 else (0.3 if p < 0.8 else 0.1)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * p))


def level_for(progress: float, levels: list, split: str = "half") -> int:
    """Ladder level at ``progress`` in [0, 1] for ladder resolutions ``levels`` (coarse to fine).

    ``split = "texels"``: each level's share of the budget is proportional to its texel count, i.e. to
    the unknowns it has to settle (a 64² level gets 75 % of an 8-16-32-64 ladder). ``"half"``: the
    finest level gets the second half and the coarser ones share the first equally.
    """
    count = len(levels)
    if count <= 1:
        return 0
    if split == "half":
        if progress >= 0.5:
            return count - 1
        return min(count - 2, int(progress * 2 * (count - 1)))
    weights = np.asarray(levels, np.float64) ** 2
    ends = np.cumsum(weights) / weights.sum()
    return int(min(count - 1, np.searchsorted(ends, progress, side="right")))


def step_seeds(seed: int, step: int, view: int) -> tuple[int, int]:
    """Forward and backward render seeds for (seed, step, view): distinct and decorrelated."""
    base = (seed * 1_000_003 + step * 1_009 + view * 17) % (2 ** 31 - 1)
    return int(base * 2 + 1), int(base * 2 + 2)


def step_views(seed: int, step: int, count: int, per_step: int) -> list[int]:
    rng = np.random.default_rng([seed, step])
    k = count if per_step <= 0 or per_step >= count else per_step
    return sorted(rng.choice(count, size=k, replace=False).tolist())


class Adam:
    """Adam on numpy arrays; its whole state is plain arrays (checkpointed)."""

    def __init__(self, beta1=0.9, beta2=0.99, eps=ADAM_EPS, uniform: bool = False):
        self.beta1, self.beta2, self.eps, self.uniform = beta1, beta2, eps, uniform
        self.m, self.v, self.t = {}, {}, {}

    def resample(self, name, old_shape, new_shape):
        """Carry the moments to a finer level: upsampled, and scaled as a texel's gradient scales (1/texels).

        Resetting them instead makes the next step a full-rate sign step on every texel, noise included:
        measured, a jump in map error at each level change.
        """
        if name not in self.m:
            return
        k = (new_shape[0] * new_shape[1]) / (old_shape[0] * old_shape[1])
        self.m[name] = resize(self.m[name], new_shape[:2]) / k
        self.v[name] = np.maximum(resize(self.v[name], new_shape[:2]), 0.0) / (k * k)

    def reset(self, name):
        self.m.pop(name, None)
        self.v.pop(name, None)
        self.t.pop(name, None)

    def step(self, name, x, g, lr):
        """Return (new x, new m, new v, new t) without changing the state (committed by the caller)."""
        m = self.m.get(name, np.zeros_like(g))
        v = self.v.get(name, np.zeros_like(g))
        t = self.t.get(name, 0) + 1
        m = self.beta1 * m + (1 - self.beta1) * g
        v = self.beta2 * v + (1 - self.beta2) * g * g
        mhat = m / (1 - self.beta1 ** t)
        vhat = v / (1 - self.beta2 ** t)
        if self.uniform and vhat.size > 1:
            # One normaliser per array (its largest texel), so that a preconditioned step keeps its shape.
            vhat = np.full_like(vhat, vhat.max())
        return x - lr * mhat / (np.sqrt(vhat) + self.eps), m, v, t


def resolution_companions(params, fitted: list[FittedParam]):
    """Scene values that must follow a map's resolution: the ``scale`` beside a ``bump`` ``height``.

    The ``bump`` plugin's slope is ``scale * (height difference per texel)``, so the same relief at a
    coarser level needs a proportionally smaller ``scale`` (docs of materials/bump.py). Each map
    named ``height`` with a sibling ``scale`` gets ``fp.scale_key``/``fp.scale_base``.
    """
    for fp in fitted:
        fp.scale_key = None
        if fp.kind != "map" or not fp.key.endswith("height.data"):
            continue
        sibling = fp.key[: -len("height.data")] + "scale"
        if sibling in params.keys():
            fp.scale_key = sibling
            fp.scale_base = float(np.asarray(params[sibling].numpy()).ravel()[0])


def set_companions(params, fp, width: int):
    if getattr(fp, "scale_key", None):
        params[fp.scale_key] = mi.Float(fp.scale_base * width / fp.full_shape[1])


def _set_scene(params, fitted: list[FittedParam], grad: bool, estimate: bool = False, answer: bool = False):
    values = {}
    for fp in fitted:
        value = fp.scene_value(fp.answer() if answer else fp.estimate() if estimate else None)
        if grad:
            dr.enable_grad(value)
        params[fp.key] = value
        values[fp.key] = value
        if fp.kind == "map":
            set_companions(params, fp, (fp.answer() if answer else fp.estimate()).shape[1])
    params.update()
    return values


def render_loss(scene, params, fitted, sensors, targets, views, spp, seed, step, loss_fn):
    """Loss over ``views`` and d loss / d (scene value) per fitted key (numpy)."""
    values = _set_scene(params, fitted, grad=True)
    total = 0.0
    for j, v in enumerate(views):
        s_fwd, s_bwd = step_seeds(seed, step, v)
        image = mi.render(scene, params, sensor=sensors[v], seed=s_fwd, seed_grad=s_bwd, spp=spp)
        loss = loss_fn(image, targets[v]) / len(views)
        dr.backward(loss)
        total += float(loss.numpy().ravel()[0]) if hasattr(loss, "numpy") else float(loss)
    grads = {key: np.asarray(dr.grad(val).numpy(), np.float64) for key, val in values.items()}
    return total, grads


# ---------------------------------------------------------------- outputs
def _atomic_write(path: Path, write):
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _write_json(path: Path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, lambda p: p.write_text(json.dumps(data, indent=1, default=_json_default)))


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def write_map(folder: Path, name: str, physical: np.ndarray, fp: FittedParam | None = None):
    from scenes.images import write_data_png, write_image

    folder.mkdir(parents=True, exist_ok=True)
    array = np.asarray(physical, np.float32)
    if array.ndim == 1:
        array = np.broadcast_to(array, (4, 4, array.size)).copy()
    if array.ndim == 2:
        array = array[..., None]
    if array.shape[2] == 2:
        array = array[..., :1]
    base = file_name(name)
    write_image(folder / f"{base}.exr", array)
    lo, hi = (fp.mapping.lo, fp.mapping.hi) if fp is not None else (0.0, 1.0)
    png = (array - lo) / (hi - lo)
    if fp is not None and array.shape[2] == 3 and "color" in fp.key:
        write_image(folder / f"{base}.png", np.clip(array, 0, 1))  # colours as sRGB
    else:
        write_data_png(folder / f"{base}.png", png[..., 0] if png.shape[2] == 1 else png)


def loss_chart(path: Path, history: list, title: str = "fit"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    t = [h["t"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].semilogy(t, [max(h["loss"], 1e-12) for h in history if True], lw=0.8)
    ax[0].set_xlabel("seconds")
    ax[0].set_ylabel("loss")
    ax[0].set_title(f"{title}: loss")
    names = sorted({n for h in history for n in h.get("map_error", {})})
    for n in names:
        pts = [(h["t"], h["map_error"][n]) for h in history if n in h.get("map_error", {})]
        ax[1].plot([p[0] for p in pts], [p[1] for p in pts], label=n)
    ax[1].set_xlabel("seconds")
    ax[1].set_ylabel("map RMSE over seen texels")
    ax[1].set_title("map error")
    if names:
        ax[1].legend()
    ax[1].grid(alpha=0.3)
    ax[0].grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------- the loop
class _Setup:
    """Everything a fit needs before its first step (scene, views, targets, parameters, coverage)."""

    def __init__(self, config: FitConfig, out_dir: Path | None, reuse_targets: bool):
        settings = config.fit
        self.config = config
        self.scene = load_scene(config)
        self.params = mi.traverse(self.scene)
        self.fitted = build_params(settings.params, self.params, settings)
        keys = [fp.key for fp in self.fitted]
        target_dir = out_dir / "targets" if out_dir is not None else None
        t = config.target
        if t.synthetic:
            self.sensors, self.held_sensors = place_cameras(self.scene, keys, t)
            cached = target_dir is not None and reuse_targets and (target_dir / "view_000.exr").exists()
            if cached:
                from scenes.images import read_image

                self.targets = [read_image(target_dir / f"view_{i:03d}.exr", "linear")
                                for i in range(len(self.sensors))]
                self.held_targets = [read_image(target_dir / f"held_{i:03d}.exr", "linear")
                                     for i in range(len(self.held_sensors))]
            else:
                self.targets = render_targets(self.scene, self.sensors, t.spp, settings.seed)
                self.held_targets = render_targets(self.scene, self.held_sensors, t.spp, settings.seed + 1)
                if target_dir is not None:
                    from scenes.images import write_image

                    for i, img in enumerate(self.targets):
                        write_image(target_dir / f"view_{i:03d}.exr", img)
                    for i, img in enumerate(self.held_targets):
                        write_image(target_dir / f"held_{i:03d}.exr", img)
        else:
            for fp in self.fitted:
                fp.truth = None
            self.sensors, self.targets, self.held_sensors, self.held_targets = load_targets(config)
        self.target_tensors = [mi.TensorXf(np.ascontiguousarray(img[..., :3], np.float32)) for img in self.targets]
        self.held_tensors = [mi.TensorXf(np.ascontiguousarray(img[..., :3], np.float32))
                             for img in self.held_targets]

        # Parameters named in init but not fitted are held at that value (or the truth).
        fitted_keys = set(keys)
        for name, value in settings.init.items():
            for key in resolve(name, self.params):
                if key in fitted_keys or value == "truth":
                    continue
                current = self.params[key]
                if isinstance(current, mi.TensorXf):
                    shape = current.shape
                    self.params[key] = mi.TensorXf(np.broadcast_to(np.resize(np.asarray(value, np.float32),
                                                                             shape[-1]), shape).copy())
                elif isinstance(current, mi.Color3f):
                    c = np.resize(np.asarray(value, np.float32), 3)
                    self.params[key] = mi.Color3f(*[float(x) for x in c])
                else:
                    self.params[key] = mi.Float(float(np.asarray(value).ravel()[0]))
        self.params.update()

        resolution_companions(self.params, self.fitted)
        # Observation: pixel samples per texel, from the fitted views, for each map.
        self.uv = {}
        for fp in self.fitted:
            shapes = shapes_for_key(self.scene, fp.key)
            ids = tuple(sorted(s.id() for s in shapes))
            if ids not in self.uv:
                self.uv[ids] = uv_observations(self.scene, self.sensors, shapes)
            fp.uv = self.uv[ids]
            if fp.kind == "map":
                cap = None if settings.max_resolution == "auto" else int(settings.max_resolution)
                if settings.max_resolution == "auto":
                    need = settings.pixels_per_texel / SIGNAL_WEIGHT.get(short_name(fp.key), 1.0)
                    finest = choose_finest(lambda shape: splat_counts(fp.uv, shape), fp.full_shape,
                                           settings.start_resolution, need)
                else:
                    finest = min(cap, max(fp.full_shape[:2]))
                fp.levels = ladder(settings.start_resolution, finest)
            # Start value: init (a value, or the truth), else the middle of the range.
            init = settings.init.get(fp.name, settings.init.get(fp.key, None))
            fp.level = 0
            if init == "truth":
                fp.initialise(fp.truth)
            elif init is not None:
                fp.initialise(init)
            else:
                fp.initialise(0.5 * (fp.mapping.lo + fp.mapping.hi))
            metric_res = settings.metric_resolution or (fp.levels[-1] if fp.kind == "map" else None)
            if fp.kind == "map":
                fp.metric_shape = level_shape(metric_res, fp.full_shape)
                fp.coverage = splat_counts(fp.uv, level_shape(fp.levels[-1], fp.full_shape))
                fp.metric_coverage = splat_counts(fp.uv, fp.metric_shape)
                fp.truth_metric = None if fp.truth is None else resize(fp.truth, fp.metric_shape)
                fp.seen_fraction = float(np.mean(fp.metric_coverage > 0))
                fp.resolved = resolved_mask(fp.metric_coverage)
                fp.resolved_fraction = float(np.mean(fp.resolved))
            else:
                fp.metric_shape, fp.coverage, fp.metric_coverage, fp.seen_fraction = None, None, None, 1.0

    def map_errors(self, which: str = "answer", resolved: bool = False) -> dict:
        """RMSE over seen texels of each parameter's answer (or current ``"estimate"``) against the truth;
        ``resolved``: over the texels the views resolve (``metrics.resolved_mask``), maps only."""
        errors = {}
        for fp in self.fitted:
            if fp.truth is None or (resolved and (fp.kind != "map" or not fp.resolved.any())):
                continue
            truth = fp.truth_metric if fp.kind == "map" else fp.truth
            value = fp.answer() if which == "answer" else fp.estimate()
            r = map_rmse(value, truth, fp.metric_coverage, fp.metric_shape, fp.offset_invariant,
                         mask=fp.resolved if resolved else None)
            errors[fp.name] = r["rmse"]
        return errors

    def held_out_loss(self, loss_fn, spp: int = 8) -> float:
        """The loss of the current estimates on the held-out views, with fixed seeds (common random numbers)."""
        _set_scene(self.params, self.fitted, grad=False, estimate=True)
        total = 0.0
        for i, sensor in enumerate(self.held_sensors):
            image = mi.render(self.scene, self.params, sensor=sensor, spp=spp, seed=90_001 + 31 * i)
            total += float(loss_fn(image, self.held_tensors[i]).numpy().ravel()[0])
        return total / max(len(self.held_sensors), 1)


def _state_arrays(fitted, adam: Adam, best_latents) -> dict:
    arrays = {}
    for fp in fitted:
        n = file_name(fp.key)
        arrays[f"latent::{n}"] = fp.latent
        if fp.average is not None:
            arrays[f"avg::{n}"] = fp.average
        if fp.selected is not None:
            arrays[f"sel::{n}"] = fp.selected
        if fp.key in adam.m:
            arrays[f"m::{n}"] = adam.m[fp.key]
            arrays[f"v::{n}"] = adam.v[fp.key]
        if best_latents is not None and fp.key in best_latents:
            arrays[f"best::{n}"] = best_latents[fp.key]
    return arrays


def _fingerprint(config: FitConfig) -> dict:
    data = to_dict(config)
    # The budget may grow on resume; everything else must match.
    for name in ("iterations", "seconds", "progress", "checkpoint_every"):
        data["fit"].pop(name, None)
    return json.loads(json.dumps(data, default=_json_default))


def fit(config: FitConfig, out_dir=None, resume: bool = False, *, grad_hook=None,
        stop_after: int | None = None) -> FitResult:
    """Fit the configured parameters; see the module docstring.

    ``out_dir``: where outputs and checkpoints go (None: nothing written, no resume).
    ``grad_hook(step, grads) -> grads``: a test hook on the latent gradients (e.g. to inject a NaN).
    ``stop_after``: behave as if interrupted (Ctrl-C) after this many steps of this call.
    """
    settings = config.fit
    out = Path(out_dir) if out_dir is not None else None
    ckpt_dir = out / "checkpoint" if out is not None else None
    if resume:
        if ckpt_dir is None or not (ckpt_dir / "state.json").exists():
            raise FitError(f"{out}: nothing to resume (no checkpoint/state.json); run without --resume first")
        state_json = json.loads((ckpt_dir / "state.json").read_text())
        if state_json.get("config") != _fingerprint(config):
            changed = [f"{t}.{k}" for t in ("scene", "target", "fit")
                       for k in set(state_json["config"].get(t, {})) | set(_fingerprint(config)[t])
                       if state_json["config"].get(t, {}).get(k) != _fingerprint(config)[t].get(k)]
            raise FitError(f"{out}: the config changed since the checkpoint ({', '.join(sorted(changed)) or '?'}); "
                           "resume needs the same config (only iterations/seconds may change)")
    setup = _Setup(config, out, reuse_targets=resume)
    fitted = setup.fitted
    loss_fn = losses.get(settings.loss)
    reg_fn = regularizers.get(settings.regularizer)
    adam = Adam(settings.beta1, settings.beta2, uniform=settings.adam_normalise == "map")
    n_views = len(setup.sensors)
    if settings.batch_views and n_views:
        try:
            step_sensors = [batch_sensor(setup.sensors)]
        except ValueError as error:
            raise ConfigError(f"fit.batch_views: {error}", config.source) from None
        step_targets = [mi.TensorXf(np.ascontiguousarray(np.concatenate(
            [np.asarray(img[..., :3], np.float32) for img in setup.targets], axis=1)))]
    else:
        step_sensors, step_targets = setup.sensors, setup.target_tensors

    state = {"step": 0, "elapsed": 0.0, "lr_scale": 1.0, "skipped": 0, "consecutive": 0, "history": [],
             "ema": None, "best_ema": None, "best_step": 0, "levels": {fp.key: 0 for fp in fitted},
             "skipped_steps": [], "interruptions": 0, "initial_error": setup.map_errors(),
             "best_held": None, "selected_step": None}
    best_latents = {fp.key: fp.latent.copy() for fp in fitted}
    if resume:
        state.update({k: v for k, v in state_json.items() if k != "config"})
        arrays = np.load(ckpt_dir / "state.npz")
        for fp in fitted:
            n = file_name(fp.key)
            fp.level = state["levels"][fp.key]
            fp.latent = arrays[f"latent::{n}"].copy()
            fp.average = arrays[f"avg::{n}"].copy() if f"avg::{n}" in arrays else None
            fp.selected = arrays[f"sel::{n}"].copy() if f"sel::{n}" in arrays else None
            fp.level_steps = state["level_steps"][fp.key]
            if f"m::{n}" in arrays:
                adam.m[fp.key] = arrays[f"m::{n}"].copy()
                adam.v[fp.key] = arrays[f"v::{n}"].copy()
                adam.t[fp.key] = state["adam_t"][fp.key]
            if f"best::{n}" in arrays:
                best_latents[fp.key] = arrays[f"best::{n}"].copy()

    def progress_of(step, elapsed):
        p = step / settings.iterations
        if settings.seconds:
            p = max(p, elapsed / settings.seconds)
        return p

    def save_checkpoint():
        if ckpt_dir is None:
            return
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        arrays = _state_arrays(fitted, adam, best_latents)
        _atomic_write(ckpt_dir / "state.npz", lambda p: np.savez(open(p, "wb"), **arrays))
        data = dict(state)
        data["levels"] = {fp.key: fp.level for fp in fitted}
        data["level_steps"] = {fp.key: fp.level_steps for fp in fitted}
        data["adam_t"] = dict(adam.t)
        data["config"] = _fingerprint(config)
        _write_json(ckpt_dir / "state.json", data)

    def write_outputs(final: bool, status: str, message: str):
        if out is None:
            return None
        for fp in fitted:
            write_map(out / "maps", fp.name, fp.answer(), fp)
        first = True
        for fp in fitted:
            if fp.kind == "map":
                from scenes.images import write_image

                if first:  # the first map's coverage, under the name the docs promise
                    write_image(out / "coverage.exr", fp.coverage.astype(np.float32))
                    first = False
                write_image(out / "coverage" / f"{file_name(fp.name)}.exr", fp.coverage.astype(np.float32))
        report = make_report(status, message, final)
        _write_json(out / "report.json", report)
        loss_chart(out / "loss.png", state["history"], title=", ".join(fp.name for fp in fitted))
        return report

    held_psnr = {}

    def make_report(status, message, final):
        per = {}
        errors = setup.map_errors()
        resolved = setup.map_errors(resolved=True)
        for fp in fitted:
            entry = {"key": fp.key, "kind": fp.kind, "range": [fp.mapping.lo, fp.mapping.hi],
                     "mapping": fp.mapping.name, "seen_fraction": fp.seen_fraction}
            if fp.kind == "map":
                entry["ladder"] = fp.levels
                entry["resolution"] = list(fp.shape[:2])
                entry["metric_resolution"] = list(fp.metric_shape)
                entry["texture_resolution"] = list(fp.full_shape[:2])
            else:
                entry["value"] = fp.answer().tolist()
            if fp.name in errors:
                entry["rmse_seen"] = errors[fp.name]
                entry["offset_invariant"] = fp.offset_invariant
                entry["rmse_initial"] = state["initial_error"].get(fp.name)
            if fp.name in resolved:
                entry["rmse_resolved"] = resolved[fp.name]
                entry["resolved_fraction"] = fp.resolved_fraction
            per[fp.name] = entry
        return {"status": status, "message": message, "final": final,
                "seconds": state["elapsed"], "iterations": state["step"],
                "skipped_steps": state["skipped"], "skipped_at": state["skipped_steps"],
                "lr_scale": state["lr_scale"], "best_step": state["best_step"],
                "selection": settings.select, "selected_step": state.get("selected_step"),
                "best_held_out_loss": state.get("best_held"),
                "views": n_views, "held_out_views": len(setup.held_sensors),
                "held_out_psnr": held_psnr, "params": per,
                "machine": f"{os.cpu_count()}-core CPU, {mi.variant()}",
                "config": _fingerprint(config), "history": state["history"]}

    # Compile the kernels before the clock starts (one throw-away forward/backward pass).
    if n_views:
        render_loss(setup.scene, setup.params, fitted, step_sensors, step_targets, [0], settings.spp,
                    settings.seed + 999_983, 0, loss_fn)
    dr.sync_thread()

    bar = None
    if settings.progress:
        from tqdm import tqdm

        bar = tqdm(total=settings.iterations, initial=state["step"], desc="pbrfit", unit="step",
                   dynamic_ncols=True, leave=True)
    status, message = "completed", ""
    steps_this_call = 0
    t_start = time.perf_counter() - state["elapsed"]
    try:
        while state["step"] < settings.iterations:
            step = state["step"]
            elapsed = time.perf_counter() - t_start
            if settings.seconds and elapsed >= settings.seconds:
                break
            if stop_after is not None and steps_this_call >= stop_after:
                raise KeyboardInterrupt
            p = progress_of(step, elapsed)
            for fp in fitted:
                level = level_for(p, fp.levels, settings.ladder_split) if fp.kind == "map" else 0
                if level != fp.level:
                    fp.set_level(level)
                    best_latents[fp.key] = fp.latent.copy()
                    adam.reset(fp.key)  # measured: better than carrying the moments over (Adam.resample)
            lr = settings.lr * schedule(settings.schedule, p, settings.final_lr_fraction) * state["lr_scale"]
            views = [0] if settings.batch_views else step_views(settings.seed, step, n_views,
                                                                   settings.views_per_step)
            loss, grads = render_loss(setup.scene, setup.params, fitted, step_sensors, step_targets,
                                      views, settings.spp, settings.seed, step, loss_fn)
            latent_grads = {}
            reg_total = 0.0
            for fp in fitted:
                g = fp.latent_gradient(grads[fp.key])
                if fp.kind == "map" and settings.reg_weight > 0 and settings.regularizer != "none":
                    value, rg = reg_fn(fp.physical())
                    reg_total += settings.reg_weight * value
                    g = g + settings.reg_weight * rg * fp.mapping.slope(fp.latent)
                latent_grads[fp.key] = g
            if grad_hook is not None:
                latent_grads = grad_hook(step, latent_grads)
            total = loss + reg_total
            finite = math.isfinite(total) and all(np.all(np.isfinite(g)) for g in latent_grads.values())
            new_state = dict(state)
            if not finite:
                # Guard: skip the step, lower the rate, count it.
                new_state["skipped"] = state["skipped"] + 1
                new_state["consecutive"] = state["consecutive"] + 1
                new_state["lr_scale"] = state["lr_scale"] * settings.nan_lr_factor
                new_state["skipped_steps"] = state["skipped_steps"] + [step]
                new_state["step"] = step + 1
                state = new_state
                if state["consecutive"] >= settings.max_skipped:
                    status = "diverged"
                    message = (f"stopped at step {step}: {state['consecutive']} steps in a row had a non-finite "
                               f"loss or gradient; the best maps (step {state['best_step']}) are kept")
                    break
                if bar is not None:
                    bar.update(1)
                continue
            updates = {}
            for fp in fitted:
                rate = lr if fp.kind == "map" else lr * settings.constant_lr / settings.lr
                g = latent_grads[fp.key]
                if fp.kind == "map" and settings.smoothing > 0:
                    # Step u with latent = P u: gradient P g, step P du (fitting/precondition.py).
                    g = precondition.smooth(g, settings.smoothing)
                    du, m, v, t = adam.step(fp.key, np.zeros_like(g), g, rate)
                    x = fp.latent + precondition.smooth(du, settings.smoothing)
                else:
                    x, m, v, t = adam.step(fp.key, fp.latent, g, rate)
                updates[fp.key] = (fp.mapping.project(x), m, v, t)
            # Commit the step at once (a Ctrl-C lands before or after, never in between).
            for fp in fitted:
                x, m, v, t = updates[fp.key]
                fp.latent = x
                adam.m[fp.key], adam.v[fp.key], adam.t[fp.key] = m, v, t
                fp.update_average(settings.averaging)
            dr.sync_thread()
            now = time.perf_counter() - t_start
            ema = total if state["ema"] is None else 0.8 * state["ema"] + 0.2 * total
            new_state.update({"step": step + 1, "elapsed": now, "consecutive": 0, "ema": ema})
            if state["best_ema"] is None or ema < state["best_ema"]:
                new_state["best_ema"] = ema
                new_state["best_step"] = step + 1
                best_latents.update({fp.key: (fp.latent if fp.average is None else fp.average).copy()
                                     for fp in fitted})
            errors = setup.map_errors()
            new_state["history"] = state["history"] + [{"step": step + 1, "t": round(now, 4), "loss": total,
                                                        "lr": lr, "map_error": errors,
                                                        "estimate_error": setup.map_errors("estimate")}]
            state = new_state
            steps_this_call += 1
            if bar is not None:
                post = {"loss": f"{total:.3g}"}
                post.update({f"err_{k}": f"{v:.3f}" for k, v in errors.items()})
                if settings.seconds:
                    post["left"] = f"{max(settings.seconds - now, 0):.0f}s"
                bar.set_postfix(post, refresh=False)
                bar.update(1)
            if (step > 10 and state["best_ema"] is not None and ema > settings.divergence_factor * state["best_ema"]):
                status = "diverged"
                message = (f"stopped at step {step + 1}: the loss ({ema:.3g}) grew past {settings.divergence_factor:g}x "
                           f"its best ({state['best_ema']:.3g}); the best maps (step {state['best_step']}) are kept")
                break
            if (settings.select == "held_out" and setup.held_sensors
                    and state["step"] % settings.select_every == 0):
                # Model selection on the held-out views: keep the estimate that explains them best.
                held = setup.held_out_loss(loss_fn)
                if math.isfinite(held) and (state["best_held"] is None or held < state["best_held"]):
                    state["best_held"], state["selected_step"] = held, state["step"]
                    for fp in fitted:
                        fp.selected = fp.estimate().copy()
                state["history"][-1]["held_out_loss"] = held
                state["history"][-1]["map_error"] = setup.map_errors()
            if state["step"] % settings.checkpoint_every == 0:
                save_checkpoint()
                write_outputs(False, "running", "")
    except KeyboardInterrupt:
        status = "interrupted"
        message = (f"interrupted at step {state['step']}; the checkpoint is saved"
                   + (f" in {ckpt_dir}; continue with --resume" if ckpt_dir else ""))
        state["interruptions"] = state.get("interruptions", 0) + 1
    finally:
        if bar is not None:
            bar.close()
    use_best = status == "diverged"
    if use_best:
        for fp in fitted:
            if best_latents[fp.key].shape == fp.latent.shape:
                fp.latent = best_latents[fp.key].copy()
                fp.average = None
    save_checkpoint()
    if status != "interrupted" and setup.held_sensors:
        _set_scene(setup.params, fitted, grad=False, answer=True)
        spp = max(4, min(config.target.spp, 32))
        for i, sensor in enumerate(setup.held_sensors):
            image = np.asarray(mi.render(setup.scene, setup.params, sensor=sensor, spp=spp,
                                         seed=777 + i).numpy())
            held_psnr[f"held_{i:03d}"] = psnr(image, setup.held_targets[i])
    if out is not None and status != "interrupted":
        write_side_by_side(out / "renders", setup, fitted)
    report = write_outputs(True, status, message)
    if report is None:
        report = make_report(status, message, True)
    maps = {fp.name: fp.answer() for fp in fitted}
    return FitResult(status=status, message=message, maps=maps, report=report, out_dir=out, params=fitted)


def write_side_by_side(folder: Path, setup: _Setup, fitted, count: int = 3, spp: int = 16):
    """``renders/view_XX.png``: target | fit | 4x absolute difference, for the first ``count`` fitted views."""
    from scenes.images import write_image

    _set_scene(setup.params, fitted, grad=False, answer=True)
    for i in range(min(count, len(setup.sensors))):
        image = np.asarray(mi.render(setup.scene, setup.params, sensor=setup.sensors[i], spp=spp,
                                     seed=4242 + i).numpy())[..., :3]
        target = np.asarray(setup.targets[i])[..., :3]
        row = np.concatenate([target, image, 4 * np.abs(image - target)], axis=1)
        write_image(folder / f"view_{i:02d}.png", np.clip(row, 0, None))


def run_fit_command(config_path, out_dir, resume: bool = False) -> int:
    """The ``pbrfit fit`` command: 0 done, 1 diverged, 2 user error, 130 interrupted (resume later)."""
    from scenes.errors import AssetError
    from .config import load_config

    try:
        config = load_config(config_path)
        result = fit(config, out_dir, resume=resume)
    except (ConfigError, AssetError, FitError) as error:
        print(f"pbrfit: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # during the setup (targets, compilation): there is nothing to resume yet
        print("pbrfit: interrupted before the first step; nothing saved", file=sys.stderr)
        return 130
    if result.status == "interrupted":
        print(f"pbrfit: {result.message}", file=sys.stderr)
        return 130
    if result.status == "diverged":
        print(f"pbrfit: error: {result.message}", file=sys.stderr)
        return 1
    errs = ", ".join(f"{n} RMSE {p['rmse_seen']:.3f} ({100 * p['seen_fraction']:.0f}% seen)"
                     for n, p in result.report["params"].items() if "rmse_seen" in p)
    print(f"pbrfit: done in {result.report['seconds']:.1f} s, {result.report['iterations']} steps"
          + (f"; {errs}" if errs else "") + f"; outputs in {out_dir}")
    return 0


__all__ = ["fit", "FitResult", "FitError", "Adam", "schedule", "level_for", "step_seeds", "step_views",
           "render_loss", "run_fit_command", "loss_chart", "write_map"]
