"""The JSON record a benchmark writes: where it goes and which machine it names (shared by the newer benchmarks)."""
from __future__ import annotations

import json
import os
import platform
from pathlib import Path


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
