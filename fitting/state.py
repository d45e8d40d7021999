"""A fit's state between steps, and its checkpoint: one file, written atomically, checked when read.

``FitState`` holds the loop's bookkeeping (step, clock, guards, history);
the latents, their averages and Adam's moments come from ``Latents``. A
checkpoint is the single file ``checkpoint/state.npz``: those arrays, the
best state so far, and a ``meta`` entry holding the ``FitState``, each map's
ladder level, the config's fingerprint and the targets' hash, as JSON.

Why one file: the arrays and the bookkeeping must describe the same step. The
file is written to a temporary name beside it, flushed and fsynced, then
renamed over the old one (a rename within a folder is atomic on POSIX file
systems) and the folder is fsynced, so a kill at any moment leaves either the
old checkpoint or the new one, never a mix. ``read_checkpoint`` refuses, in one
line naming the file, a file that is truncated, misses an entry, or whose
arrays do not have the shapes its levels say.
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

CHECKPOINT_NAME = "state.npz"
FORMAT_VERSION = 2
#: At most about this many history entries in a report (and twice as many, plus the recent ones, in memory and
#: in the checkpoint): one dict per step would grow a long fit's memory and the report rewritten at every
#: checkpoint without bound (docs/performance.md).
HISTORY_POINTS = 2000
#: ``FitState`` fields that a checkpoint written before them lacks (their defaults are right for it).
OPTIONAL_FIELDS = {"view_reference", "released_at"}


class FitError(RuntimeError):
    """A fit that cannot start or go on (resume without a checkpoint, a damaged checkpoint): one clear line."""


@dataclass
class FitState:
    step: int = 0
    #: Seconds spent in steps (the budget's clock: metrics, checkpoints and pictures are not counted).
    elapsed: float = 0.0
    lr_scale: float = 1.0
    skipped: int = 0
    consecutive: int = 0
    skipped_at: list = field(default_factory=list)
    history: list = field(default_factory=list)
    #: Smallest running median of the relative loss so far (the divergence guard's reference) and where it was.
    best_median: float | None = None
    best_step: int = 0
    interruptions: int = 0
    initial_error: dict = field(default_factory=dict)
    #: (step, seconds, parameter, resolution) at every ladder change, for the charts.
    level_changes: list = field(default_factory=list)
    #: Each view's first loss, by view number (a string: JSON's keys), that its later losses are divided by.
    view_reference: dict = field(default_factory=dict)
    #: The step at which the detail decay was released (fitting/release.py), None before.
    released_at: int | None = None

    def relative_loss(self, views, losses) -> float | None:
        """The mean over ``views`` of each one's loss over its first loss (None where no view has a first loss
        above zero). The divergence guard reads this, not the loss: with one view a step, the loss is mostly
        *which* view was drawn (measured on the metalness sphere: 1e-5 to 0.08 between its 8 views), and a
        running median of 25 draws swung 19x with the views alone (docs/performance.md)."""
        ratios = []
        for view, loss in zip(views, losses):
            reference = self.view_reference.setdefault(str(view), float(loss))
            if reference > 0:
                ratios.append(float(loss) / reference)
        return float(np.mean(ratios)) if ratios else None

    def compact(self, recent: int):
        """Thin the history once it is long, keeping the last ``recent`` entries whole (the guards read them)."""
        if len(self.history) > 2 * HISTORY_POINTS + recent:
            self.history = thinned(self.history[:-recent]) + self.history[-recent:]

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict, path) -> "FitState":
        names = {f.name for f in fields(cls)}
        missing = names - set(data) - OPTIONAL_FIELDS
        if missing:
            raise FitError(f"{path}: damaged checkpoint (no {', '.join(sorted(missing))}); "
                           "start again without --resume")
        state = cls(**{k: data[k] for k in names if k in data})
        if "view_reference" not in data:
            state.best_median = None  # a median of raw losses: the guard starts again on relative ones
        return state


def thinned(history: list, points: int = HISTORY_POINTS) -> list:
    """At most about ``points`` entries of ``history``, evenly spaced, and its last one. Half the budget goes to
    the entries carrying a map error or a held-out loss (every few steps only), so that their curves keep
    their points too."""
    if len(history) <= points + 1:
        return list(history)

    def even(indices: list, count: int) -> list:
        if len(indices) <= count:
            return indices
        return [indices[i] for i in np.unique(np.linspace(0, len(indices) - 1, count).round().astype(int))]

    marked = [i for i, h in enumerate(history) if "map_error" in h or "held_out_loss" in h]
    plain = [i for i, h in enumerate(history) if not ("map_error" in h or "held_out_loss" in h)]
    kept_marked = even(marked, points // 2)
    keep = set(kept_marked) | set(even(plain, points - len(kept_marked))) | {len(history) - 1}
    return [history[i] for i in sorted(keep)]


def fsync_dir(folder: Path):
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_checkpoint(folder: Path, meta: dict, arrays: dict):
    """Write ``checkpoint/state.npz`` atomically (see the module docstring)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / CHECKPOINT_NAME
    tmp = folder / f".{CHECKPOINT_NAME}.tmp"
    payload = dict(arrays)
    payload["meta"] = np.array(json.dumps(dict(meta, format=FORMAT_VERSION)))
    with open(tmp, "wb") as handle:
        np.savez(handle, **payload)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    fsync_dir(folder)


def read_checkpoint(folder: Path) -> tuple[dict, dict]:
    """(meta, arrays) of ``checkpoint/state.npz``; ``FitError`` naming the file when it is missing or damaged."""
    path = folder / CHECKPOINT_NAME
    if not path.is_file():
        raise FitError(f"{folder.parent}: nothing to resume (no checkpoint/{CHECKPOINT_NAME}); "
                       "run without --resume first")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as error:
        raise FitError(f"{path}: damaged checkpoint ({type(error).__name__}: {error}); "
                       "start again without --resume") from None
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except (KeyError, ValueError) as error:
        raise FitError(f"{path}: damaged checkpoint (no readable meta entry: {error}); "
                       "start again without --resume") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
        raise FitError(f"{path}: not a checkpoint of this pbrfit version; start again without --resume")
    for name in ("state", "levels", "level_steps", "config", "targets"):
        if name not in meta:
            raise FitError(f"{path}: damaged checkpoint (no {name!r} in its meta); start again without --resume")
    return meta, arrays


def check_arrays(path, fitted, meta: dict, arrays: dict):
    """Every fitted key has a latent of the shape its level says, and Adam moments (and an average) to match."""
    for fp in fitted:
        key = fp.key
        if key not in meta["levels"] or key not in meta["level_steps"]:
            raise FitError(f"{path}: the checkpoint does not hold {fp.name}; start again without --resume")
        level = meta["levels"][key]
        if not isinstance(level, int) or not 0 <= level < len(fp.levels):
            raise FitError(f"{path}: {fp.name}'s ladder level {level!r} does not exist; start again without --resume")
        shape = tuple(fp.shape_at(level))
        latent = arrays.get(f"latent::{key}")
        if latent is None or tuple(latent.shape) != shape:
            got = None if latent is None else tuple(latent.shape)
            raise FitError(f"{path}: {fp.name}'s latent has shape {got}, but its level {level} needs {shape}; "
                           "the checkpoint is inconsistent, start again without --resume")
        for name in ("adam_m", "adam_v"):
            moment = arrays.get(f"{name}::{key}")
            if moment is None or moment.size != latent.size:
                raise FitError(f"{path}: {fp.name}'s optimiser state does not match its latent; "
                               "start again without --resume")
        if f"adam_t::{key}" not in arrays:
            raise FitError(f"{path}: {fp.name} has no optimiser step count; start again without --resume")
        avg = arrays.get(f"average::{key}")
        if avg is not None and tuple(avg.shape) != shape:
            raise FitError(f"{path}: {fp.name}'s average does not match its latent; start again without --resume")
        for name, array in arrays.items():
            if name.endswith(f"::{key}") and array.dtype.kind == "f" and not np.all(np.isfinite(array)):
                raise FitError(f"{path}: {name} holds non-finite values; start again without --resume")


__all__ = ["FitState", "FitError", "thinned", "HISTORY_POINTS", "write_checkpoint", "read_checkpoint", "check_arrays", "CHECKPOINT_NAME"]
