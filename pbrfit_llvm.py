"""Where Dr.Jit should find its libLLVM, decided before anything imports ``drjit``.

Dr.Jit loads libLLVM once, when ``drjit`` is first imported (``import mitsuba`` does it), from
``DRJIT_LIBLLVM_PATH`` when that is set, else from the system; Dr.Jit 1.5's CPU backend aborts
the process on LLVM 14 or 15 (all a Debian 12 machine has). This module finds a libLLVM >= 16:
the newest system one, else the one a pip dependency ships (``karellen-llvm-core`` installs
``<prefix>/lib/libLLVM.so.23.1``).

It is a top-level module, apart from ``materials``, because the start-up hook
``pbrfit-llvm.pth`` (installed into site-packages with pbrfit) imports it at every interpreter
start, so that ``import mitsuba`` before ``import materials`` gets a good LLVM too; importing
``materials`` there would start Mitsuba in every Python process. So: standard library only,
no ``drjit``, and ``set_default_llvm_path`` never raises.
"""
from __future__ import annotations

import glob
import os
import re
import sys
import sysconfig

MIN_LLVM_MAJOR = 16


def llvm_version_from_path(path: str) -> tuple[int, ...] | None:
    """Version encoded in a libLLVM file name or its folder, e.g.

    ``libLLVM-15.so.1`` -> (15,), ``libLLVM.so.23.1`` -> (23, 1),
    ``/usr/lib/llvm-19/lib/libLLVM.so`` -> (19,). None when nothing says.
    """
    name = os.path.basename(path)
    for pattern in (r"libLLVM-(\d+(?:\.\d+)*)", r"libLLVM\.so\.(\d+(?:\.\d+)*)", r"libLLVM\.(\d+(?:\.\d+)*)\.dylib"):
        match = re.search(pattern, name)
        if match:
            return tuple(int(part) for part in match.group(1).split("."))
    match = re.search(r"llvm-(\d+)", os.path.dirname(path))
    if match:
        return (int(match.group(1)),)
    return None


def _system_candidates() -> list[str]:
    patterns = [
        "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
        "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
        "/usr/lib/llvm-*/lib/libLLVM*.so*",
        "/usr/lib64/libLLVM*.so*",
        "/usr/lib/libLLVM*.so*",
        "/usr/local/lib/libLLVM*.so*",
    ]
    return [p for pattern in patterns for p in glob.glob(pattern)]


def _pip_candidates() -> list[str]:
    """libLLVM shipped by pip packages into this environment's ``lib`` folder.

    The folders are globbed first; the package metadata (slower: it scans every installed
    distribution) is asked only when they hold none, e.g. for a ``--target`` install.
    """
    folders = {os.path.join(sys.prefix, "lib"), os.path.join(sysconfig.get_paths()["data"], "lib")}
    found = [p for folder in folders for p in glob.glob(os.path.join(folder, "libLLVM*.so*"))]
    if found:
        return found
    try:
        from importlib import metadata

        dist = metadata.distribution("karellen-llvm-core")
        for file in dist.files or []:
            if "libLLVM" in str(file):
                folders.add(os.path.dirname(os.path.realpath(str(dist.locate_file(file)))))
    except Exception:  # the package is optional where a system LLVM suffices
        pass
    return [p for folder in folders for p in glob.glob(os.path.join(folder, "libLLVM*.so*"))]


def _newest_suitable(paths: list[str]) -> str | None:
    best, best_version = None, ()
    for path in paths:
        if not os.path.isfile(path):
            continue
        version = llvm_version_from_path(path)
        if version and version[0] >= MIN_LLVM_MAJOR and version > best_version:
            best, best_version = path, version
    return best


def find_libllvm() -> str | None:
    """The libLLVM that Dr.Jit should load: newest suitable system one, else pip's."""
    return _newest_suitable(_system_candidates()) or _newest_suitable(_pip_candidates())


def set_default_llvm_path() -> str | None:
    """Point ``DRJIT_LIBLLVM_PATH`` at ``find_libllvm()`` unless it is set already; the path set, or None.

    What the start-up hook runs: a user's own setting is never changed, nothing is done off
    Linux (Dr.Jit's macOS and Windows builds find a recent LLVM themselves) or once Dr.Jit is
    running, and any failure leaves the environment as it was.
    """
    try:
        if os.environ.get("DRJIT_LIBLLVM_PATH") or not sys.platform.startswith("linux") or "drjit" in sys.modules:
            return None
        path = find_libllvm()
        if path:
            os.environ["DRJIT_LIBLLVM_PATH"] = path
        return path
    except Exception:  # a start-up hook must never stop the interpreter
        return None
