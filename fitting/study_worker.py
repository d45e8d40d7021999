"""The worker side of ``pbrfit study``: one run in a Dask worker process, and what the client asks of workers.

``run_one(run, out_root, token, threads, timeout)`` runs one fit (``fitting.fit``) or the tutorial
loop (``fitting.baseline.baseline_fit``) into ``out_root/runs/<id>/`` and returns its table row; it
never raises for a failed fit (failures are data). ``stop_study(token)`` stops a study's runs on this
worker: a fit stops at its next step and saves its checkpoint (through the fit's per-step hook);
the tutorial loop, which has no checkpoint, is interrupted where it is. ``check_access`` and
``host_census`` answer the client's checks (can this worker read the study's files, how many cores).
A run that starts from a procedural corpus case gets its scene function here, rebuilt from the
case's name (``fitting/corpus.py``): a function travels in no config.
"""
from __future__ import annotations

import copy
import ctypes
import json
import math
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np

#: Worker-process state: the threads running fits (so that Ctrl-C and timeouts can interrupt them) and the
#: studies told to stop (their queued runs then return at once).
_RUNNING: dict = {}
_STOPPED: set = set()
_LOCK = threading.Lock()


def _raise_in_thread(ident: int, exc=KeyboardInterrupt) -> None:
    """Raise ``exc`` in another Python thread at its next bytecode (the fit then saves its checkpoint)."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(ident), ctypes.py_object(exc))


def stop_study(token: str) -> int:
    """On a worker: stop the study's queued runs and ask its running ones to stop; returns how many ran.

    A fit stops at its next step (it then saves its checkpoint, as on Ctrl-C); the tutorial loop, which
    has no checkpoint, is interrupted where it is.
    """
    with _LOCK:
        _STOPPED.add(token)
        running = [entry for (tok, _), entry in _RUNNING.items() if tok == token]
        for entry in running:
            _request_stop(entry)
    return len(running)


def _request_stop(entry: dict) -> None:
    entry["stop"].set()
    if not entry["cooperative"]:
        _raise_in_thread(entry["thread"])


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def set_threads(threads: int) -> int:
    """Dr.Jit's thread count for this process (``import materials`` first: it picks a working libLLVM)."""
    import materials  # noqa: F401  (its import is the point: Dr.Jit's libLLVM before Dr.Jit starts)
    import drjit as dr

    if dr.thread_count() != threads:
        dr.set_thread_count(threads)
    return dr.thread_count()


def _summary(report: dict) -> dict:
    """The table's per-run columns from a fit's report."""
    row = {"status": report.get("status"), "message": report.get("message", ""),
           "seconds": report.get("seconds"), "iterations": report.get("iterations")}
    errors, identifiable, starts = [], [], []
    for name, entry in report.get("params", {}).items():
        for key in ("rmse_seen", "rmse_identifiable", "seen_fraction"):
            if key in entry:
                row[f"{name}.{key}"] = entry[key]
        if entry.get("rmse_seen") is not None:
            errors.append(entry["rmse_seen"])
            identifiable.append(entry.get("rmse_identifiable", entry["rmse_seen"]))
            starts.append(entry.get("rmse_initial"))
    psnrs = list(report.get("held_out_psnr", {}).values())
    row["held_out_psnr"] = float(sum(psnrs) / len(psnrs)) if psnrs else None
    # One error per run for the charts: the mean over the fitted parameters of each one's RMSE over the seen
    # texels, the measure every method has (the tutorial loop reports no identifiable part), so that "twice
    # the best method's" compares like with like; the identifiable part, where the fit reports it, apart.
    row["error"] = mean(errors)
    row["error_identifiable"] = mean(identifiable)
    row["error_initial"] = mean(starts) if None not in starts else None
    return row


def mean(values: list):
    return float(sum(values) / len(values)) if values else None


def _baseline_report(config, method: dict, out: Path) -> dict:
    """Run the tutorial loop and write a ``report.json`` with a fit's fields where they apply."""
    import mitsuba as mi

    from .baseline import baseline_fit
    from .metrics import psnr
    from .outputs import write_json, write_map

    seconds = config.fit.seconds or 30.0
    result = baseline_fit(config, seconds, resolution=method["resolution"], lr=method["lr"], spp=config.fit.spp,
                          max_steps=config.fit.iterations)
    setup = result["problem"]
    spp = max(4, min(config.target.spp, 32))
    held = {}
    for i, sensor in enumerate(setup.held_sensors):  # the scene holds the loop's last maps
        image = np.asarray(mi.render(setup.scene, setup.params, sensor=sensor, spp=spp, seed=777 + i).numpy())
        held[f"held_{i:03d}"] = psnr(image, setup.held_targets[i])
    start = result["history"][0]["map_error"]
    params = {}
    for fp in setup.fitted:
        entry = {"key": fp.key, "kind": fp.kind, "seen_fraction": fp.seen_fraction}
        if fp.name in result["final"]:
            entry["rmse_seen"] = result["final"][fp.name]
            entry["rmse_initial"] = start.get(fp.name)
        if fp.name in result["rmse_resolved"]:
            entry["rmse_resolved"] = result["rmse_resolved"][fp.name]
        params[fp.name] = entry
        write_map(out / "maps", fp, np.asarray(result["maps"][fp.name]))
    finite = all(math.isfinite(e["rmse_seen"]) for e in params.values() if "rmse_seen" in e)
    report = {"status": "completed" if finite else "diverged",
              "message": "" if finite else "the tutorial loop ended with a non-finite map error",
              "final": True, "method": "baseline", "seconds": result["seconds"], "iterations": result["steps"],
              "held_out_psnr": held, "params": params, "views": len(setup.sensors),
              "held_out_views": len(setup.held_sensors),
              "history": [h for k, h in enumerate(result["history"]) if k % max(1, len(result["history"]) // 300) == 0]}
    write_json(out / "report.json", report)
    return report


def run_one(run: dict, out_root: str, token: str, threads, timeout: float | None = None) -> dict:
    """Run one fit (or the tutorial loop) into ``out_root/runs/<id>/``; return its table row.

    Called in a worker process. ``threads``: Dr.Jit's thread count, or a {worker address: count} map.
    Never raises for a failed fit: the row records the status and message; the same row is kept in
    ``runs/<id>/row.json`` so that ``--resume`` can skip it.
    """
    started = time.time()
    out = Path(out_root) / "runs" / run["id"]
    out.mkdir(parents=True, exist_ok=True)
    row = {"id": run["id"], "method": run["method"], "seed": run["seed"], **run["axes"], "axis": run["varied"],
           "worker": worker_name(), "started": started}
    history_file = out / "attempts.json"
    attempts = json.loads(history_file.read_text()) if history_file.exists() else []
    if token in _STOPPED:  # the study was stopped before this run began
        return {**row, "status": "interrupted", "message": "not started (the study was stopped)",
                "attempts": len(attempts)}
    resume = (out / "checkpoint" / "state.json").exists() and run["baseline"] is None
    attempts.append({"worker": row["worker"], "started": started, "resumed": resume})
    history_file.write_text(json.dumps(attempts))
    row.update(attempts=len(attempts), resumed=resume)
    if isinstance(threads, dict):
        threads = _threads_here(threads)
    row["threads"] = set_threads(int(threads))
    (out / "run.json").write_text(json.dumps({"id": run["id"], "method": run["method"], "seed": run["seed"],
                                              "axes": run["axes"], "base": run["source"], "baseline": run["baseline"],
                                              "corpus": run.get("corpus"), "config": run["data"]}, indent=1,
                                             default=str))
    key = (token, run["id"])
    stop = threading.Event()
    entry = {"thread": threading.get_ident(), "stop": stop, "cooperative": run["baseline"] is None}
    timer, timed_out = None, threading.Event()
    if timeout:
        def on_timeout():
            with _LOCK:
                if key in _RUNNING:
                    timed_out.set()
                    _request_stop(entry)
        timer = threading.Timer(timeout, on_timeout)
        timer.daemon = True
    try:
        with _LOCK:
            _RUNNING[key] = entry
        if timer is not None:
            timer.start()
        report = _execute(run, out, resume, stop)
        row.update(_summary(report))
    except KeyboardInterrupt:
        row.update(status="interrupted", message="interrupted before the first step")
    except Exception as error:  # noqa: BLE001  (failures are data: record it, let the others finish)
        message = " ".join(str(error).split()) or type(error).__name__
        # An interruption that landed inside Dr.Jit comes back wrapped in its RuntimeError.
        status = "interrupted" if stop.is_set() else "error"
        row.update(status=status, message=f"{type(error).__name__}: {message}")
    finally:
        if timer is not None:
            timer.cancel()
        with _LOCK:
            _RUNNING.pop(key, None)
    if timed_out.is_set() and row["status"] == "interrupted":
        row.update(status="timeout", message=f"stopped after the run's {timeout:g} s timeout "
                                               f"({row.get('message', '')})")
    row["wall_seconds"] = time.time() - started
    (out / "row.json").write_text(json.dumps(row, default=str))
    return row


def _execute(run: dict, out: Path, resume: bool, stop: threading.Event) -> dict:
    """The fit itself; its report dict."""
    from .config import config_from_dict
    from .optimize import fit
    from .study import with_scene_function

    # A procedural corpus case's scene is a function: rebuilt here from the case's name (fitting/corpus.py).
    data = with_scene_function(copy.deepcopy(run["data"]), run.get("corpus"))
    config = config_from_dict(data, base_dir=run["base_dir"], path=run["source"])
    if run["baseline"] is not None:
        return _baseline_report(config, run["baseline"], out)
    def stop_at_step(run_state):  # a hook after every step: the fit's own Ctrl-C path (checkpoint, "interrupted")
        if stop.is_set():
            raise KeyboardInterrupt

    resuming = resume and (out / "checkpoint" / "state.npz").is_file()
    # A run folder is this run's own (its id hashes its config): a fresh start may replace what it holds.
    return fit(config, out, resume=resuming, overwrite=not resuming, hooks=[stop_at_step]).report


def _threads_here(threads_by_worker: dict) -> int:
    """This worker's share of its host's cores (from the client's census), 1 for a worker that joined later."""
    try:
        from distributed import get_worker

        return int(threads_by_worker.get(get_worker().address, 1))
    except (ImportError, ValueError):
        return 1


def check_access(files: list, out_root: str) -> list:
    """On a worker: the problems it has with the study's files (unreadable) and output folder (unwritable)."""
    problems = [f"cannot read {f}" for f in files if not os.access(f, os.R_OK)]
    try:
        Path(out_root, "runs").mkdir(parents=True, exist_ok=True)
        probe = Path(out_root, "runs", f".probe-{os.getpid()}")
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        problems.append(f"cannot write {out_root} ({error.strerror or error})")
    return problems


def host_census() -> dict:
    """On a worker: its host name and core count (for the thread share)."""
    return {"host": socket.gethostname(), "cores": os.cpu_count() or 1}


__all__ = ["run_one", "stop_study", "set_threads", "worker_name", "check_access", "host_census"]
