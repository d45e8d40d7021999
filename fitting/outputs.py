"""Everything a fit writes: the output folder and its lock, maps, targets, the report, charts, renders, a page.

Every file is written the atomic way (a temporary name in the same folder,
fsynced, then renamed over the final one), so a reader, or a fit killed at any
moment, sees either the old file or the new one, never half of one.

The folder is locked for the fit's lifetime (``fcntl.flock`` on
``.pbrfit.lock``): a second fit into the same folder is refused in one line,
and since the kernel drops the lock when its process ends, a killed fit never
leaves it stuck. A fresh fit into a folder that holds a checkpoint is refused
unless ``--resume`` or ``--overwrite`` says what to do with it.
"""
from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path

import numpy as np

from .params import file_name
from .state import CHECKPOINT_NAME, FitError

LOCK_NAME = ".pbrfit.lock"


# ---------------------------------------------------------------- atomic files
def atomic_write(path: Path, write) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path`` (same suffix), fsync it, rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def strict_json(value):
    """``value`` with NaN and infinities as None and numpy scalars as Python numbers (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    return str(value)


def write_json(path: Path, data) -> Path:
    text = json.dumps(strict_json(data), indent=1, allow_nan=False)
    return atomic_write(path, lambda p: p.write_text(text))


def write_image_atomic(path: Path, array) -> Path:
    from scenes.images import write_image

    return atomic_write(path, lambda p: write_image(p, array))


def write_data_png_atomic(path: Path, array) -> Path:
    from scenes.images import write_data_png

    return atomic_write(path, lambda p: write_data_png(p, array))


# ---------------------------------------------------------------- the folder
class OutputFolder:
    """The output folder of one fit: locked, checked writable, and never touched before the fit can start."""

    def __init__(self, path, resume: bool = False, overwrite: bool = False):
        self.path = Path(path)
        self.checkpoint_dir = self.path / "checkpoint"
        self._lock = None
        if self.path.exists() and not self.path.is_dir():
            raise FitError(f"{self.path}: exists and is not a folder")
        has_checkpoint = (self.checkpoint_dir / CHECKPOINT_NAME).exists()
        if resume and not has_checkpoint:
            raise FitError(f"{self.path}: nothing to resume (no checkpoint/{CHECKPOINT_NAME}); "
                           "run without --resume first")
        if has_checkpoint and not resume and not overwrite:
            raise FitError(f"{self.path}: holds the checkpoint of another fit; continue it with --resume, "
                           "or start again with --overwrite")

    def __enter__(self):
        self.lock()
        return self

    def __exit__(self, *exc):
        self.unlock()

    def lock(self):
        import fcntl

        try:
            self.path.mkdir(parents=True, exist_ok=True)
            handle = open(self.path / LOCK_NAME, "a+")
        except OSError as error:
            raise FitError(f"{self.path}: cannot write there ({error.strerror or error})") from None
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            owner = handle.read().strip() or "?"
            handle.close()
            raise FitError(f"{self.path}: another fit is writing to this folder (pid {owner}); wait for it or "
                           "choose another --out") from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        self._lock = handle
        self.check_writable()

    def unlock(self):
        if self._lock is not None:
            self._lock.close()  # closing the file releases the lock
            self._lock = None

    def check_writable(self):
        """Fail before any rendering where an output could not be written (read-only folders, files in the way);
        only the folder itself is created here."""
        for sub in ("", "maps", "coverage", "targets", "renders", "checkpoint"):
            folder = self.path / sub
            if folder.exists() and not folder.is_dir():
                raise FitError(f"{folder}: exists and is not a folder; move it away")
            if sub and not folder.exists():
                continue  # created when first written, under a folder just found writable
            probe = folder / ".pbrfit-write-test"
            try:
                probe.write_text("")
                probe.unlink()
            except OSError as error:
                raise FitError(f"{folder}: cannot write there ({error.strerror or error})") from None

    # -------------------------------------------------------------- targets
    def write_targets(self, problem):
        for i, img in enumerate(problem.targets):
            write_image_atomic(self.path / "targets" / f"view_{i:03d}.exr", img)
        for i, img in enumerate(problem.held_targets):
            write_image_atomic(self.path / "targets" / f"held_{i:03d}.exr", img)

    def read_targets(self, views: int, held: int) -> tuple[list, list]:
        """The targets a fit started with, for its resume; each must exist and be finite."""
        from scenes.images import read_image

        def read(name):
            path = self.path / "targets" / name
            if not path.is_file():
                raise FitError(f"{path}: missing; the targets of the checkpoint are gone, start again without "
                               "--resume")
            image = read_image(path, "linear")
            if not np.all(np.isfinite(image)):
                raise FitError(f"{path}: holds non-finite pixels; start again without --resume")
            return image

        return ([read(f"view_{i:03d}.exr") for i in range(views)],
                [read(f"held_{i:03d}.exr") for i in range(held)])


# ---------------------------------------------------------------- maps
def write_map(folder: Path, fp, physical: np.ndarray):
    """``<name>.exr`` (physical values) and ``<name>.png`` (colours as sRGB, data mapped from its range)."""
    array = np.asarray(physical, np.float32)
    if array.ndim == 1:
        array = np.broadcast_to(array, (4, 4, array.size)).copy()
    if array.ndim == 2:
        array = array[..., None]
    if array.shape[2] == 2:
        array = array[..., :1]
    base = file_name(fp.name)
    write_image_atomic(folder / f"{base}.exr", array)
    if fp.color and array.shape[2] == 3:
        write_image_atomic(folder / f"{base}.png", np.clip(array, 0, 1))
    else:
        lo, hi = fp.mapping.lo, fp.mapping.hi
        png = np.clip((array - lo) / (hi - lo), 0, 1)
        write_data_png_atomic(folder / f"{base}.png", png[..., 0] if png.shape[2] == 1 else png)


def write_uncertainty(folder: Path, fp, sigma: np.ndarray):
    """``uncertainty/<name>.exr``: sigma in the parameter's own units on the map's grid; the PNG shows it against
    the prior's spread (white: the views say nothing)."""
    array = np.asarray(sigma, np.float32)
    if array.ndim == 1:
        array = np.broadcast_to(array, (4, 4, array.size)).copy()
    if array.ndim == 2:
        array = array[..., None]
    base = file_name(fp.name)
    write_image_atomic(folder / f"{base}.exr", array)
    prior = (fp.mapping.hi - fp.mapping.lo) / math.sqrt(12.0)
    write_data_png_atomic(folder / f"{base}.png", np.clip(array.max(axis=-1) / prior, 0, 1))


def write_coverage(out: Path, fitted):
    first = True
    for fp in fitted:
        if fp.kind != "map" or fp.coverage is None:
            continue
        cov = fp.coverage.astype(np.float32)
        if first:  # the first map's coverage, under the name the docs promise
            write_image_atomic(out / "coverage.exr", cov)
            first = False
        write_image_atomic(out / "coverage" / f"{file_name(fp.name)}.exr", cov)


def write_side_by_side(folder: Path, problem, count: int = 3, spp: int = 16):
    """``renders/view_XX.png``: target | fit | 4x absolute difference, for the first ``count`` fitted views
    (the scene must hold the answer)."""
    for i in range(min(count, len(problem.sensors))):
        image = problem.render(problem.sensors[i], spp, 4242 + i)[..., :3]
        target = np.asarray(problem.targets[i])[..., :3]
        row = np.concatenate([target, image, 4 * np.abs(image - target)], axis=1)
        write_image_atomic(folder / f"view_{i:02d}.png", np.clip(row, 0, None))


# ---------------------------------------------------------------- charts
def running_median(values, window: int) -> np.ndarray:
    values = np.asarray(values, np.float64)
    if len(values) == 0:
        return values
    half = max(1, window // 2)
    return np.array([np.median(values[max(0, i - half): i + half + 1]) for i in range(len(values))])


def loss_chart(path: Path, history: list, level_changes: list = (), title: str = "fit"):
    """Loss against seconds (raw, faint; a running median over ~5 % of the steps on top; the held-out loss
    where it was measured) and map error against seconds, with the ladder's changes marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    t = np.array([h["t"] for h in history])
    loss = np.array([max(h["loss"], 1e-12) if h.get("loss") is not None else np.nan for h in history])
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    ax[0].semilogy(t, loss, lw=0.5, alpha=0.3, color="C0", label="loss per step")
    window = max(5, len(loss) // 20)
    ax[0].semilogy(t, running_median(loss, window), lw=1.6, color="C0", label=f"running median ({window} steps)")
    held = [(h["t"], h["held_out_loss"]) for h in history if h.get("held_out_loss") is not None]
    if held:
        ax[0].semilogy(*zip(*held), "o-", ms=3, color="C3", label="held-out views")
    names = sorted({n for h in history for n in (h.get("map_error") or {})})
    for n in names:
        pts = [(h["t"], h["map_error"][n]) for h in history
               if (h.get("map_error") or {}).get(n) is not None]
        if pts:
            ax[1].plot(*zip(*pts), label=n)
    for a in ax:
        for change in level_changes:
            a.axvline(change["t"], color="0.6", lw=0.8, ls="--")
        a.grid(alpha=0.3)
        a.set_xlabel("seconds (steps only)")
    if level_changes:
        top = ax[0].get_ylim()[1]
        for change in level_changes:
            ax[0].text(change["t"], top, f" {change['name']} {change['resolution']}²", fontsize=7,
                       rotation=90, va="top", color="0.4")
    ax[0].set_ylabel("loss")
    ax[0].set_title(f"{title}: loss")
    ax[0].legend(fontsize=7)
    ax[1].set_ylabel("map RMSE over seen texels")
    ax[1].set_title("map error (truth known)" if names else "map error: no truth known")
    if names:
        ax[1].legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=90))
    plt.close(fig)


# ---------------------------------------------------------------- the page
def release_text(entry: dict) -> str:
    """One line for a map's ``release`` record (fitting/release.py): which branch the views kept, and by how much
    the released map rendered better or worse than the decayed one."""
    decayed, released = entry.get("loss_decayed"), entry.get("loss_released")
    kept = f"{entry.get('kept', '?')} kept"
    if not decayed or released is None:
        return kept
    gain = (decayed - released) / decayed
    error = entry.get("standard_error") or 0.0
    errors = f", {abs(decayed - released) / error:.1f} standard errors" if error > 0 else ""
    at = f"; released at step {entry['at_step']}" if entry.get("at_step") is not None else ""
    return f"{kept} (the released map rendered {abs(gain):.1%} {'better' if gain >= 0 else 'worse'}{errors}{at})"


def _figure_rows(report: dict) -> list[tuple[str, str]]:
    rows = [("status", report.get("status", "?")), ("message", report.get("message") or ""),
            ("steps", str(report.get("iterations"))), ("seconds (steps)", f"{report.get('seconds') or 0:.1f}")]
    if report.get("analysis_stages"):  # where the time after the budget went, the costliest stage first
        stages = sorted(report["analysis_stages"].items(), key=lambda item: -item[1])
        rows.append(("seconds (analysis)", f"{report.get('analysis_seconds') or 0:.1f}: " +
                     ", ".join(f"{name} {seconds:.1f}" for name, seconds in stages)))
    for name, p in (report.get("params") or {}).items():
        for field_name in ("model", "rmse_seen", "rmse_initial", "rmse_resolved", "rmse_identifiable",
                           "identifiable_fraction", "calibration", "seen_fraction", "value"):
            value = p.get(field_name)
            if value is None:
                continue
            text = f"{value:.4f}" if isinstance(value, float) else json.dumps(value)
            rows.append((f"{name}: {field_name}", text))
        causes = p.get("unidentifiable_by")
        if isinstance(causes, dict) and causes:
            rows.append((f"{name}: not identifiable, by", ", ".join(
                f"{term.replace('_', ' ')} {100 * share:.0f} % of seen texels"
                for term, share in sorted(causes.items(), key=lambda item: -item[1]))))
        if isinstance(p.get("release"), dict):
            rows.append((f"{name}: release", release_text(p["release"])))
    for line in report.get("warnings") or []:
        rows.append(("warning", line))
    for view, db in (report.get("held_out_psnr") or {}).items():
        rows.append((f"held-out PSNR {view} (dB)", "?" if db is None else f"{db:.2f}"))
    return rows


def _stage(report: dict) -> str:
    if report.get("status") == "interrupted":
        return "interrupted: continue with --resume"
    return "final" if report.get("final") else "written while the fit runs; reload to update"


def write_index(out: Path, report: dict):
    """``index.html``: the report's figures, the maps, the curves and the renders, linking only files that exist
    (rewritten at every checkpoint, so it can be opened while the fit runs)."""
    out = Path(out)
    esc = html.escape
    rows = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in _figure_rows(report))
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>pbrfit fit: {esc(str(out.name))}</title>",
             "<style>body{font-family:sans-serif;margin:1.5em;max-width:1200px}img{max-width:100%;"
             "image-rendering:pixelated;border:1px solid #ccc}th{text-align:left;padding-right:1em}"
             "figure{display:inline-block;margin:0.4em;vertical-align:top}figcaption{font-size:85%}</style>",
             "</head><body>", f"<h1>pbrfit fit</h1><p>{esc(report.get('status', ''))} ({esc(_stage(report))})</p>",
             f"<table>{rows}</table>"]

    def figure(rel: str, caption: str, width: int | None = None):
        if (out / rel).is_file():
            style = f" style='width:{width}px'" if width else ""
            parts.append(f"<figure><a href='{esc(rel)}'><img src='{esc(rel)}'{style}></a>"
                         f"<figcaption>{esc(caption)}</figcaption></figure>")

    parts.append("<h2>Curves</h2>")
    figure("loss.png", "loss and map error against seconds")
    parts.append("<h2>Maps</h2>")
    for name in (report.get("params") or {}):
        base = file_name(name)
        figure(f"maps/{base}.png", f"{name}: fitted", 220)
        figure(f"truth/{base}.png", f"{name}: truth", 220)
        figure(f"error/{base}.png", f"{name}: |error| x 4 (seen texels)", 220)
        figure(f"uncertainty/{base}.png", f"{name}: sigma / prior spread (white: unknown)", 220)
    parts.append("<h2>Renders (target | fit | 4x difference)</h2>")
    for png in sorted((out / "renders").glob("view_*.png")) if (out / "renders").is_dir() else []:
        figure(f"renders/{png.name}", png.stem)
    files = [rel for rel in ("fitted.glb", "report.json", "coverage.exr", f"checkpoint/{CHECKPOINT_NAME}")
             if (out / rel).is_file()]
    parts.append("<h2>Files</h2><ul>" + "".join(f"<li><a href='{esc(r)}'>{esc(r)}</a></li>" for r in files)
                 + "</ul></body></html>")
    text = "\n".join(parts)
    atomic_write(out / "index.html", lambda p: p.write_text(text, encoding="utf-8"))


def write_truth_and_error(out: Path, fp, answer: np.ndarray):
    """``truth/<name>.png`` and ``error/<name>.png`` (4x |fit - truth| on the seen texels) on the metric grid."""
    if fp.truth is None or fp.metric_shape is None:
        return
    truth = fp.truth_metric
    fitted = fp.on_metric_grid(answer)
    lo, hi = fp.mapping.lo, fp.mapping.hi
    seen = fp.metric_coverage > 0
    err = np.abs(fitted - truth).mean(axis=-1) / (hi - lo)
    err = np.where(seen, np.clip(4 * err, 0, 1), 0.0)
    base = file_name(fp.name)
    if fp.color and truth.shape[-1] == 3:
        write_image_atomic(out / "truth" / f"{base}.png", np.clip(truth, 0, 1))
    else:
        write_data_png_atomic(out / "truth" / f"{base}.png", np.clip((truth[..., 0] - lo) / (hi - lo), 0, 1))
    write_data_png_atomic(out / "error" / f"{base}.png", err)


__all__ = ["atomic_write", "strict_json", "write_json", "OutputFolder", "write_map", "write_coverage",
           "write_side_by_side", "loss_chart", "write_index", "write_truth_and_error", "running_median",
           "write_image_atomic"]
