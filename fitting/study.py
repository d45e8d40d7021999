"""Studies: many fits over a grid of settings, methods and seeds, run on a Dask cluster, into one table.

``pbrfit study STUDY.toml --out DIR [--scheduler ADDRESS] [--workers N] [--resume]``. The study file::

    [study]
    base = "fit.toml"              # any fit config (relative to the study file)
    seeds = [0, 1, 2]              # each run's fit.seed
    design = "product"             # "product": the grid's Cartesian product; "axes": each axis alone
    timeout = 600                  # optional: seconds of wall time per run before it is stopped

    [grid]                         # dotted keys into the fit config
    "fit.spp" = [2, 8, 32]
    "target.views" = [2, 4, 8]
    lighting = [                   # a named axis: each value a table of overrides with a label
        { label = "sky", "scene.environment" = "sky" },
        { label = "one light", "scene.environment" = "none", "scene.lights" = [{ type = "point" }] },
    ]

    [methods.pbrfit]               # named method variants, each a table of overrides ({} = the defaults)
    [methods.tutorial]
    baseline = true                # the tutorial loop (fitting/baseline.py) on the same scene and targets

Each grid cell x method x seed is one run, written to ``DIR/runs/<id>/`` like
``pbrfit fit --out``; the id is a hash of the run's full config, so the same
id always means the same fit. A named axis's value may also carry
``base = "other.toml"`` to switch the base config (a study over several cases),
or ``corpus = "dark"`` to start from a case of the corpus (``fitting/corpus.py``;
``[study] corpus = "dark"`` makes one the base), and ``methods = ["pbrfit"]`` to
run that value with those methods only. ``[study] overrides`` (dotted keys) apply
to every run, before the cell's and the method's.

The runs go to a ``dask.distributed`` cluster: a ``LocalCluster`` of worker
processes sized to the machine (each worker sets Dr.Jit's thread count so that
workers x threads <= cores), or an existing one (``--scheduler``). Workers
must see the same paths as the client: the study checks every worker can read
the base configs' files and write the output folder, and refuses otherwise.

Failures are data: a run that raises, diverges or times out is recorded with its
status and message. Ctrl-C interrupts the running fits (each saves its
checkpoint) and writes the table; ``--resume`` keeps the finished runs, resumes
the interrupted ones from their checkpoints and never repeats a finished one.
Results: ``DIR/results.parquet`` and ``DIR/results.csv`` (one row per run),
charts and ``DIR/index.html`` (``fitting/study_charts.py``). What runs in the workers is in
``fitting/study_worker.py``; this module is the study file and the client. See docs/studies.md.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

# The worker side (fitting/study_worker.py); the client sends these functions to the workers.
from .study_worker import check_access, host_census, run_one, stop_study

#: Statuses of a run that count as finished: ``--resume`` never repeats them.
FINISHED = ("completed", "diverged", "error", "timeout")
#: Keys of a method table that choose the method rather than override the config.
METHOD_KEYS = ("baseline", "baseline_resolution", "baseline_lr")
#: Keys of a named axis's value that are not config overrides.
VALUE_KEYS = ("label", "base", "corpus", "methods")
#: The keys of ``[study]``.
STUDY_KEYS = ("base", "corpus", "seeds", "design", "timeout", "overrides")
#: The memory a worker process needs for a small fit (Mitsuba, Dr.Jit's kernels, the targets); bounds
#: the default worker count on small machines.
WORKER_MEMORY_BYTES = 1.5e9


class StudyError(ValueError):
    """A mistake in a study file or its set-up: one line naming the file and the problem."""


@dataclass
class Run:
    """One fit of a study: its full config (as TOML-shaped data), method and grid values."""
    id: str
    method: str
    seed: int
    axes: dict  # column -> value (a named axis: its label)
    data: dict  # {"scene": ..., "target": ..., "fit": ...}
    base_dir: str
    source: str  # the base config file, or "corpus:<case>"
    baseline: dict | None = None  # {"resolution", "lr"} for the tutorial loop, None for pbrfit's fit
    varied: str | None = None  # design = "axes": the axis this run varies (None: the base point)
    invalid: str | None = None  # the config's one-line error, when the overrides make it invalid
    corpus: str | None = None  # the corpus case it starts from (its scene function is rebuilt where it runs)


@dataclass
class Study:
    path: Path
    runs: list
    axes: list  # the grid's column names, in file order
    methods: list
    design: str = "product"
    timeout: float | None = None
    files: list = field(default_factory=list)  # the files the workers must be able to read


# ---------------------------------------------------------------- the study file
def _read_toml(path: Path, what: str) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise StudyError(f"{path}: cannot read the {what} ({error.strerror or error})") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise StudyError(f"{path}: invalid TOML in the {what}: {error}") from None


def set_dotted(data: dict, key: str, value) -> None:
    """``data["fit"]["spp"] = value`` for ``key = "fit.spp"``; creates the tables on the way."""
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = node[part] = {}
        node = child
    node[parts[-1]] = copy.deepcopy(value)


def _flatten(table: dict, prefix: str = "") -> dict:
    """Nested override tables to dotted keys (``{fit = {spp = 2}}`` -> ``{"fit.spp": 2}``)."""
    flat = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and name in ("scene", "target", "fit"):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def _is_config_key(key: str) -> bool:
    return key.split(".", 1)[0] in ("scene", "target", "fit") and "." in key


def _source(path: Path, where: str, table: dict):
    """Where a value's (or the study's) config starts: ("file", name), ("corpus", case) or None."""
    if "base" in table and "corpus" in table:
        raise StudyError(f"{path}: {where} has both base and corpus; a run starts from one of them")
    if "corpus" in table:
        if not isinstance(table["corpus"], str) or not table["corpus"]:
            raise StudyError(f"{path}: {where}.corpus must name a corpus case, e.g. \"dark\"")
        return ("corpus", table["corpus"])
    if "base" in table:
        if not isinstance(table["base"], str) or not table["base"]:
            raise StudyError(f"{path}: {where}.base must be the path of a fit config")
        return ("file", table["base"])
    return None


def _value_methods(path: Path, where: str, value: dict):
    """A named axis value's ``methods`` list (None: every method)."""
    if "methods" not in value:
        return None
    names = value["methods"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise StudyError(f"{path}: {where}.methods must be a non-empty list of method names")
    return tuple(names)


def _axis_values(path: Path, key: str, values) -> list:
    """The values of one grid axis, as [(column value, {dotted key: override}, source or None, methods or None)]."""
    if not isinstance(values, list) or not values:
        raise StudyError(f"{path}: grid.{key!r} must be a non-empty list of values")
    if _is_config_key(key):
        return [(v, {key: v}, None, None) for v in values]
    out = []
    for value in values:
        if not isinstance(value, dict) or "label" not in value:
            raise StudyError(f"{path}: grid.{key!r} is a named axis (not a dotted key into [scene], [target] or "
                             "[fit]); each value must be a table with a 'label' and dotted overrides")
        where = f"grid.{key!r} value {value['label']!r}"
        overrides = _flatten({k: v for k, v in value.items() if k not in VALUE_KEYS})
        bad = [k for k in overrides if not _is_config_key(k)]
        if bad:
            raise StudyError(f"{path}: {where}: {bad[0]!r} is not a dotted key into [scene], [target] or [fit]")
        out.append((str(value["label"]), overrides, _source(path, where, value), _value_methods(path, where, value)))
    return out


def _study_overrides(path: Path, table) -> dict:
    """``[study] overrides``: dotted keys applied to every run before the cell's."""
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise StudyError(f"{path}: study.overrides must be a table of dotted keys, e.g. {{ \"fit.seconds\" = 15 }}")
    overrides = _flatten(table)
    bad = [k for k in overrides if not _is_config_key(k)]
    if bad:
        raise StudyError(f"{path}: study.overrides: {bad[0]!r} is not a dotted key into [scene], [target] or [fit]")
    return overrides


def _methods(path: Path, table) -> dict:
    if table is None:
        return {"pbrfit": ({}, None)}
    if not isinstance(table, dict) or not table or not all(isinstance(v, dict) for v in table.values()):
        raise StudyError(f"{path}: [methods] must hold named tables, e.g. [methods.pbrfit]")
    methods = {}
    for name, entry in table.items():
        overrides = _flatten({k: v for k, v in entry.items() if k not in METHOD_KEYS})
        bad = [k for k in overrides if not _is_config_key(k)]
        if bad:
            raise StudyError(f"{path}: methods.{name}: {bad[0]!r} is not a dotted key into [scene], [target] or "
                             f"[fit] (nor one of {', '.join(METHOD_KEYS)})")
        baseline = None
        if entry.get("baseline", False) is True:
            baseline = {"resolution": int(entry.get("baseline_resolution", 256)),
                        "lr": float(entry.get("baseline_lr", 0.05))}
        elif entry.get("baseline", False) is not False:
            raise StudyError(f"{path}: methods.{name}.baseline must be true or false")
        methods[name] = (overrides, baseline)
    return methods


def _cells(axes: dict, design: str) -> list:
    """Grid cells as [(varied axis or None, {axis: (column value, overrides, source, methods)})]."""
    names = list(axes)
    if not names:
        return [(None, {})]
    if design == "product":
        return [(None, dict(zip(names, combo))) for combo in itertools.product(*(axes[n] for n in names))]
    # "axes": the base point, then each axis's values alone (the others at the base config's value).
    cells = [(None, {})]
    for name in names:
        cells += [(name, {name: value}) for value in axes[name]]
    return cells


def run_id(data: dict, base_dir: str, baseline, corpus: str | None = None) -> str:
    """A hash of everything that defines the fit: the same id always means the same fit."""
    fields = {"config": data, "base_dir": base_dir, "baseline": baseline}
    if corpus is not None:  # the scene function the config leaves out, by its case's name
        fields["corpus"] = corpus
    text = json.dumps(fields, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def with_scene_function(data: dict, corpus: str | None) -> dict:
    """A run's config with its corpus case's scene function put back (procedural cases); ``data`` itself
    for any other run. Called where the config is read: the client's check and the worker's fit."""
    from .corpus import scene_function

    function = scene_function(corpus) if corpus else None
    if function is None:
        return data
    data = dict(data)
    data["scene"] = {**data.get("scene", {}), "scene_dict": function}
    return data


def load_study(path) -> Study:
    """Read a study file and expand its runs (grid cells x methods x seeds); raises ``StudyError``."""
    from .config import ConfigError, config_from_dict

    path = Path(path)
    data = _read_toml(path, "study file")
    unknown = sorted(set(data) - {"study", "grid", "methods"})
    if unknown:
        raise StudyError(f"{path}: unknown table [{unknown[0]}]; a study has [study], [grid] and [methods]")
    head = data.get("study")
    if not isinstance(head, dict) or not ("base" in head or "corpus" in head):
        raise StudyError(f"{path}: [study] needs base = \"fit.toml\" (the fit config the runs start from) or "
                         "corpus = \"case\" (a case of the corpus)")
    extra = sorted(set(head) - set(STUDY_KEYS))
    if extra:
        raise StudyError(f"{path}: [study] has no key {extra[0]!r}; known keys: {', '.join(STUDY_KEYS)}")
    study_source = _source(path, "[study]", head)
    study_overrides = _study_overrides(path, head.get("overrides"))
    seeds = head.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                           for s in seeds):
        raise StudyError(f"{path}: study.seeds must be a non-empty list of integers, got {seeds!r}")
    design = head.get("design", "product")
    if design not in ("product", "axes"):
        raise StudyError(f"{path}: study.design must be \"product\" or \"axes\", got {design!r}")
    timeout = head.get("timeout")
    if timeout is not None and (isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or timeout <= 0):
        raise StudyError(f"{path}: study.timeout must be a positive number of seconds, got {timeout!r}")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise StudyError(f"{path}: [grid] must be a table of dotted keys and their lists of values")
    axes = {key: _axis_values(path, key, values) for key, values in grid.items()}
    methods = _methods(path, data.get("methods"))
    for values in axes.values():
        for label, _, _, only in values:
            unknown_methods = [m for m in only or () if m not in methods]
            if unknown_methods:
                raise StudyError(f"{path}: grid value {label!r}: no method {unknown_methods[0]!r}; the methods are: "
                                 f"{', '.join(methods)}")
    base_for = _BaseConfigs(path)

    runs = []
    for varied, cell in _cells(axes, design):
        source = next((v[2] for v in cell.values() if v[2]), None) or study_source
        allowed = [set(v[3]) for v in cell.values() if v[3]]
        for method, (method_overrides, baseline) in methods.items():
            if any(method not in names for names in allowed):
                continue
            for seed in seeds:
                base = base_for(source)
                config = copy.deepcopy(base.data)
                for overrides in [study_overrides] + [v[1] for v in cell.values()] + [method_overrides]:
                    for key, value in overrides.items():
                        set_dotted(config, key, value)
                set_dotted(config, "fit.seed", seed)
                set_dotted(config, "fit.progress", False)  # no bars inside workers
                columns = {name: (cell[name][0] if name in cell else None) for name in axes}
                invalid = None
                try:
                    config_from_dict(with_scene_function(copy.deepcopy(config), base.corpus), base_dir=base.folder,
                                     path=base.source)
                except ConfigError as error:
                    invalid = " ".join(str(error).split())
                runs.append(Run(id=run_id(config, str(base.folder), baseline, base.corpus), method=method, seed=seed,
                                axes=columns, data=config, base_dir=str(base.folder), source=base.source,
                                baseline=baseline, varied=varied, invalid=invalid, corpus=base.corpus))
    if not runs:
        raise StudyError(f"{path}: no run: every cell's methods exclude every method")
    if all(r.invalid for r in runs):
        raise StudyError(f"{path}: no run has a valid config; the first: {runs[0].invalid}")
    files = sorted(set(base_for.files) | {p for r in runs if not r.invalid for p in _referenced_files(r)})
    return Study(path=path, runs=runs, axes=list(axes), methods=list(methods), design=design,
                 timeout=float(timeout) if timeout else None, files=files)


@dataclass
class _Base:
    """A run's starting config: its data, the folder its relative paths resolve against, its name."""
    data: dict
    folder: Path
    source: str
    corpus: str | None = None


class _BaseConfigs:
    """The study's base configs, each read (a file) or built (a corpus case) once."""

    def __init__(self, study_path: Path):
        self.study_path = study_path
        self.cache = {}
        self.files = []  # the base config files (the workers must read them)

    def __call__(self, source) -> _Base:
        if source not in self.cache:
            self.cache[source] = self._load(*source)
        return self.cache[source]

    def _load(self, kind: str, name: str) -> _Base:
        if kind == "file":
            file = (self.study_path.parent / name).resolve()
            self.files.append(str(file))
            return _Base(_read_toml(file, "base config"), file.parent, str(file))
        from .corpus import CaseUnavailable, study_config

        try:
            data, _ = study_config(name)
        except CaseUnavailable as error:
            raise StudyError(f"{self.study_path}: {error}") from None
        # Relative paths in a corpus run's overrides resolve against the study file's folder.
        return _Base(data, self.study_path.parent.resolve(), f"corpus:{name}", corpus=name)


def _referenced_files(run: Run) -> list:
    """Files and folders the run's config names that exist here (the workers must see them too)."""
    found = []

    def walk(value):
        if isinstance(value, dict):
            for v in value.values():
                walk(v)
        elif isinstance(value, list):
            for v in value:
                walk(v)
        elif isinstance(value, str) and value and ("/" in value or "." in value):
            candidate = Path(value).expanduser()
            candidate = candidate if candidate.is_absolute() else Path(run.base_dir) / candidate
            if candidate.exists():
                found.append(str(candidate.resolve()))

    walk(run.data.get("scene", {}))
    walk(run.data.get("target", {}))
    return found


# ---------------------------------------------------------------- the client side
def default_workers(cores: int | None = None, memory: float | None = None) -> int:
    """One single-threaded worker per core, as many as memory allows (independent fits at one thread each
    beat one fit on all cores: Dr.Jit's parallel efficiency on small images is below 1, docs/studies.md)."""
    cores = cores or os.cpu_count() or 1
    if memory is None:
        try:
            import psutil

            memory = psutil.virtual_memory().total
        except ImportError:
            memory = cores * WORKER_MEMORY_BYTES
    return max(1, min(cores, int(memory // WORKER_MEMORY_BYTES)))


def _package_root() -> str:
    """The folder holding this ``fitting`` package, so that spawned workers import this very code."""
    return str(Path(__file__).resolve().parent.parent)


def start_local_cluster(workers: int):
    """A ``LocalCluster`` of single-threaded worker processes that ignore Ctrl-C (the client handles it)."""
    import logging
    import signal

    from distributed import LocalCluster

    env = {"PYTHONPATH": os.pathsep.join([_package_root()] + [p for p in os.environ.get("PYTHONPATH", "")
                                                             .split(os.pathsep) if p])}
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if threading.current_thread() is threading.main_thread() \
        else None
    try:
        # Children inherit the ignored SIGINT, so a Ctrl-C reaches the client alone, which then stops each
        # fit so that it saves its checkpoint.
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                            silence_logs=logging.ERROR, env=env, memory_limit=0)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _thread_shares(client) -> dict:
    """{worker address: Dr.Jit threads} so that on each host the workers' threads sum to its cores."""
    census = client.run(host_census)
    nthreads = client.nthreads()
    per_host = {}
    for address, info in census.items():
        per_host.setdefault(info["host"], []).append(address)
    shares = {}
    for host, addresses in per_host.items():
        slots = sum(nthreads.get(a, 1) for a in addresses)
        cores = census[addresses[0]]["cores"]
        for a in addresses:
            shares[a] = max(1, cores // slots)
    return shares


def _check_workers(client, study: Study, out_root: str) -> None:
    problems = client.run(check_access, study.files, out_root)
    for address, found in sorted(problems.items()):
        if found:
            raise StudyError(f"{study.path}: worker {address} {found[0]}; workers must see the same paths as "
                             "the client (a shared file system, mounted at the same place)")


def _load_rows(out: Path, runs: list) -> dict:
    rows = {}
    for run in runs:
        file = out / "runs" / run.id / "row.json"
        if file.exists():
            try:
                rows[run.id] = json.loads(file.read_text())
            except (OSError, json.JSONDecodeError):
                pass
    return rows


def _invalid_row(run: Run) -> dict:
    return {"id": run.id, "method": run.method, "seed": run.seed, **run.axes, "axis": run.varied,
            "status": "error", "message": run.invalid, "worker": None, "attempts": 0}


@dataclass
class StudyOutcome:
    table: object  # pandas.DataFrame, one row per run
    interrupted: bool
    out_dir: Path
    counts: dict


def run_study(study_path, out_dir, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, progress: bool = True, on_result=None, charts: bool = True) -> StudyOutcome:
    """Run a study's runs on a Dask cluster and write its table, charts and page.

    ``on_result(row)``: called on the client after each run (a test may raise KeyboardInterrupt there to
    stand for Ctrl-C). Raises ``StudyError`` for a mistake in the study or its set-up.
    """
    from distributed import Client

    study = load_study(study_path)
    out = Path(out_dir).resolve()
    done = _load_rows(out, study.runs)
    if done and not resume:
        raise StudyError(f"{out}: already holds runs of a study; continue it with --resume or choose another --out")
    rows = {rid: row for rid, row in done.items() if row.get("status") in FINISHED}
    for run in study.runs:
        if run.invalid and run.id not in rows:
            rows[run.id] = _invalid_row(run)
    # Two cells can be the same fit (under design = "axes", a value equal to the base point's): one run.
    todo = list({r.id: r for r in study.runs if r.id not in rows}.values())
    out.mkdir(parents=True, exist_ok=True)
    token = f"{out}:{time.time()}"
    interrupted = False
    cluster = None
    counts = {"total": len(study.runs), "skipped": len(rows)}
    try:
        if todo:
            if scheduler:
                try:
                    client = Client(scheduler, timeout=20)
                except (OSError, TimeoutError) as error:
                    raise StudyError(f"{scheduler}: cannot reach the scheduler ({error})") from None
            else:
                cluster = start_local_cluster(workers or min(default_workers(), len(todo)))
                client = Client(cluster)
            try:
                interrupted = _run_on(client, study, out, todo, token, rows, progress, on_result)
            finally:
                client.close()
    finally:
        if cluster is not None:
            cluster.close()
    table = write_results(study, out, rows)
    if charts:
        from .study_charts import write_page

        write_page(study, out, table)
    counts.update(finished=sum(1 for r in rows.values() if r.get("status") in FINISHED),
                  failed=sum(1 for r in rows.values() if r.get("status") in ("diverged", "error", "timeout")))
    return StudyOutcome(table=table, interrupted=interrupted, out_dir=out, counts=counts)


def _run_on(client, study, out, todo, token, rows, progress, on_result) -> bool:
    """Submit the runs, collect rows as they come; on Ctrl-C stop the workers' fits cleanly. True if stopped."""
    from distributed import as_completed, wait

    client.wait_for_workers(1, timeout=60)
    _check_workers(client, study, str(out))
    shares = _thread_shares(client)
    futures = {}
    for run in todo:
        payload = {"id": run.id, "method": run.method, "seed": run.seed, "axes": run.axes, "varied": run.varied,
                   "data": run.data, "base_dir": run.base_dir, "source": run.source, "baseline": run.baseline,
                   "corpus": run.corpus}
        # pure=False: a resumed run is the same id but new work; retries=0: a failed run is data.
        futures[client.submit(run_one, payload, str(out), token, shares, study.timeout, key=f"run-{run.id}-{token}",
                              pure=False)] = run
    slots = sum(client.nthreads().values())
    bar = _Progress(len(study.runs), len(rows), slots, progress)
    try:
        for future in as_completed(list(futures)):
            row = _row_of(future, futures[future])
            rows[row["id"]] = row
            bar.update(row, running=min(slots, sum(1 for f in futures if not f.done())))
            if on_result is not None:
                on_result(row)
        return False
    except KeyboardInterrupt:
        bar.note("stopping: each running fit saves its checkpoint")
        client.run(stop_study, token)
        pending = [f for f in futures if not f.done()]
        wait(pending, timeout=120)
        for future in futures:
            if future.done():
                row = _row_of(future, futures[future])
                if row["status"] in FINISHED or row["id"] not in rows:
                    rows[row["id"]] = row
        client.cancel([f for f in futures if not f.done()])
        return True
    finally:
        bar.close()


def _row_of(future, run: Run) -> dict:
    try:
        return future.result()
    except Exception as error:  # noqa: BLE001  (a worker lost mid-run, an unpicklable result: still data)
        return {"id": run.id, "method": run.method, "seed": run.seed, **run.axes, "axis": run.varied,
                "status": "error", "message": f"{type(error).__name__}: {' '.join(str(error).split())}",
                "worker": None}


class _Progress:
    """A bar: runs done / failed / running and the time left (tqdm's estimate from the runs' pace)."""

    def __init__(self, total, done, slots, enabled):
        self.failed = 0
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, desc="study", unit="run", dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}] {postfix}")
            self.bar.set_postfix_str(f"failed 0, running {min(slots, total - done)}")

    def update(self, row, running):
        if row.get("status") in ("diverged", "error", "timeout"):
            self.failed += 1
        if self.bar is not None:
            self.bar.set_postfix_str(f"failed {self.failed}, running {running}", refresh=False)
            self.bar.update(1)

    def note(self, text):
        if self.bar is not None:
            self.bar.write(f"pbrfit: {text}")

    def close(self):
        if self.bar is not None:
            self.bar.close()


# ---------------------------------------------------------------- the table
def table_of(study: Study, rows: dict):
    """One row per run (pending ones included), columns in the documented order."""
    import pandas as pd

    records = []
    for run in study.runs:
        row = dict(rows.get(run.id) or {"status": "pending", "message": ""})
        # The run's own grid values (the result may be shared with another cell that is the same fit).
        row.update({"id": run.id, "method": run.method, "seed": run.seed, **run.axes, "axis": run.varied})
        records.append(row)
    frame = pd.DataFrame.from_records(records)
    head = ["id", "method", "seed"] + study.axes + ["status", "message", "seconds", "iterations"]
    params = sorted(c for c in frame.columns if c.endswith((".rmse_seen", ".rmse_identifiable", ".seen_fraction")))
    tail = ["held_out_psnr", "worker"]
    for column in head + tail:
        if column not in frame.columns:
            frame[column] = None
    rest = [c for c in frame.columns if c not in head + params + tail]
    frame = frame[head + params + tail + rest]
    for column in study.axes:
        frame[column] = _plain_column(frame[column])
    for column in ("seconds", "iterations", "held_out_psnr", "error", "error_identifiable", "error_initial",
                   "wall_seconds"):
        if column in frame.columns:
            frame[column] = pd.to_numeric(frame[column], errors="coerce")
    _errors_from_params(frame)
    return frame


def _errors_from_params(frame) -> None:
    """``error`` (the mean of each fitted parameter's RMSE over its seen texels: every method's measure) and
    ``error_identifiable`` (the identifiable part where the report gives it, else the seen one), from the
    per-parameter columns, so that rows written by any version of the worker read the same."""
    import pandas as pd

    names = [c[:-len(".rmse_seen")] for c in frame.columns if c.endswith(".rmse_seen")]
    if not names:
        return
    seen = pd.DataFrame({n: pd.to_numeric(frame[f"{n}.rmse_seen"], errors="coerce") for n in names})
    identifiable = pd.DataFrame({n: pd.to_numeric(frame[f"{n}.rmse_identifiable"], errors="coerce")
                                 if f"{n}.rmse_identifiable" in frame.columns else seen[n] for n in names}).fillna(seen)
    has = seen.notna().any(axis=1)
    for column, values in (("error", seen), ("error_identifiable", identifiable)):
        before = pd.to_numeric(frame[column], errors="coerce") if column in frame.columns else float("nan")
        frame[column] = values.mean(axis=1).where(has, before)


def _plain_column(series):
    """Grid values as one parquet type: numbers stay numbers; lists and tables become JSON text."""
    # A run that leaves an axis unset (design = "axes") reaches here as None or as pandas' NaN: both are empty.
    values = [json.dumps(v, sort_keys=True) if isinstance(v, (list, dict)) else
              None if isinstance(v, float) and math.isnan(v) else v for v in series]
    if all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in values):
        return series.__class__(values, index=series.index, dtype="float64" if any(
            isinstance(v, float) for v in values) or None in values else "int64")
    return series.__class__([None if v is None else str(v) for v in values], index=series.index, dtype="object")


def write_results(study: Study, out: Path, rows: dict):
    table = table_of(study, rows)
    tmp = out / "results.parquet.tmp"
    table.to_parquet(tmp, engine="pyarrow", index=False)
    tmp.replace(out / "results.parquet")
    table.to_csv(out / "results.csv", index=False)
    return table


# ---------------------------------------------------------------- the command
def run_study_command(study_path, out_dir, scheduler=None, workers=None, resume=False) -> int:
    """``pbrfit study``: 0 all runs finished (failed ones included), 2 user error, 130 interrupted."""
    from .config import ConfigError

    if workers is not None and workers < 1:
        print("pbrfit: error: --workers must be at least 1", file=sys.stderr)
        return 2
    if workers is not None and scheduler:
        print("pbrfit: error: --workers sizes the local cluster; with --scheduler the cluster's own workers run "
              "the study", file=sys.stderr)
        return 2
    try:
        outcome = run_study(study_path, out_dir, scheduler=scheduler, workers=workers, resume=resume)
    except (StudyError, ConfigError) as error:
        print(f"pbrfit: error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2
    c = outcome.counts
    if outcome.interrupted:
        print(f"pbrfit: study interrupted: {c['finished']} of {c['total']} runs finished; the table is in "
              f"{outcome.out_dir}; continue with --resume", file=sys.stderr)
        return 130
    print(f"pbrfit: study done: {c['finished']} runs ({c['failed']} failed, {c['skipped']} kept from before); "
          f"{outcome.out_dir / 'results.parquet'}, {outcome.out_dir / 'index.html'}")
    return 0


__all__ = ["load_study", "run_study", "run_study_command", "run_one", "check_access", "Study", "Run", "StudyError",
           "StudyOutcome", "default_workers", "start_local_cluster", "table_of", "FINISHED"]
