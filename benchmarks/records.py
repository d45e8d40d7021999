"""The JSON record a benchmark writes: where it goes and which machine it names, and a module constant changed for a
run (shared by the newer benchmarks)."""
from __future__ import annotations

import json
import os
import platform
from pathlib import Path


def override(assignment: str):
    """``--set fitting.coarse.COARSER_LEVELS=0``: a module constant of the method, changed for this run (an
    ablation: a part of the analysis on the very same estimates, or of the fit on the corpus's cases); returns
    (name, {"was": ..., "now": ...}) for the record."""
    import ast
    import importlib

    name, _, text = assignment.partition("=")
    module_name, _, attribute = name.strip().rpartition(".")
    try:
        module = importlib.import_module(module_name)
        old = getattr(module, attribute)
        value = ast.literal_eval(text.strip())
    except (ImportError, AttributeError, ValueError, SyntaxError) as error:
        raise SystemExit(f"pbrfit: error: --set {assignment}: {type(error).__name__}: {error}") from error
    setattr(module, attribute, value)
    return name.strip(), {"was": repr(old), "now": repr(value)}


def machine() -> str:
    """"x86_64, 2-core CPU, llvm_ad_rgb": the architecture, the cores and the Mitsuba variant of this run."""
    import mitsuba as mi

    return f"{platform.machine()}, {os.cpu_count()}-core CPU, {mi.variant()}"


def write_record(folder: Path, name: str, record: dict) -> Path:
    """``record`` as ``folder/name`` (the folder made if absent), and one line saying so."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(json.dumps(record, indent=2))
    print(f"\nwrote {path}")
    return path
