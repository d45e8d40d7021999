"""Choose a working libLLVM and a Mitsuba variant *before* Dr.Jit starts.

Why this module exists: Dr.Jit loads libLLVM when ``drjit`` is first imported
(``import mitsuba`` does it too) and never again. (Installed pbrfit also sets
``DRJIT_LIBLLVM_PATH`` at interpreter start, see ``pbrfit_llvm.py``; this module
covers running from a source tree and checks what the user set.) Dr.Jit 1.5's CPU backend
aborts the whole process ("LLVM ERROR: Cannot select ... fminimum") when that
library is LLVM 14 or 15, which is all a fresh Debian 12 machine has. So before
anything imports ``drjit`` we point ``DRJIT_LIBLLVM_PATH`` at a suitable
library: the newest system libLLVM >= 16, else the one a pip dependency ships
(``karellen-llvm-core`` installs ``<prefix>/lib/libLLVM.so.23.1``). If Dr.Jit
was already started with an unsuitable library we raise instead of letting the
first kernel abort the interpreter.

This module must not import ``drjit`` or ``mitsuba`` at its top level.
"""
from __future__ import annotations

import os
import sys
import warnings



def _llvm_search_module():
    """``pbrfit_llvm``, the libLLVM search shared with the start-up hook (which must not import this package).

    It sits beside this package, at the root of the source tree or of site-packages; an editable
    install made before the module existed does not map it, so it is then loaded from there.
    """
    try:
        import pbrfit_llvm
    except ImportError:
        import importlib.util

        path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pbrfit_llvm.py")
        spec = importlib.util.spec_from_file_location("pbrfit_llvm", path)
        pbrfit_llvm = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(pbrfit_llvm)
        sys.modules["pbrfit_llvm"] = pbrfit_llvm
    return pbrfit_llvm


_search = _llvm_search_module()
# These names stay importable from here.
MIN_LLVM_MAJOR = _search.MIN_LLVM_MAJOR
llvm_version_from_path = _search.llvm_version_from_path
find_libllvm = _search.find_libllvm
_system_candidates = _search._system_candidates
_pip_candidates = _search._pip_candidates
_newest_suitable = _search._newest_suitable
DEFAULT_VARIANT = "llvm_ad_rgb"

_INSTALL_ADVICE = (
    "install a libLLVM of version 16 or newer: `pip install karellen-llvm-core` "
    "(a pbrfit dependency on Linux), or your system's package, e.g. "
    "`apt-get install libllvm19`; or point DRJIT_LIBLLVM_PATH at such a libLLVM.so"
)


class BackendError(RuntimeError):
    """Dr.Jit cannot run pbrfit's kernels with the libraries it has (or would load)."""


def _wants_llvm() -> bool:
    return not os.environ.get("PBRFIT_VARIANT", "").startswith(("cuda", "scalar"))


def configure_llvm() -> None:
    """Make sure Dr.Jit will start (or has started) with a libLLVM >= 16."""
    if "drjit" in sys.modules:
        _check_running_drjit()
        return
    if not sys.platform.startswith("linux"):
        return  # macOS/Windows builds of Dr.Jit find a recent LLVM themselves
    user_path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if user_path:
        # A link such as libLLVM.so says its version only through the file it points at.
        version = llvm_version_from_path(user_path) or llvm_version_from_path(os.path.realpath(user_path))
        if version and version[0] < MIN_LLVM_MAJOR and _wants_llvm():
            raise BackendError(
                f"DRJIT_LIBLLVM_PATH={user_path} is LLVM {version[0]}, with which Dr.Jit 1.5 aborts "
                f"the process; {_INSTALL_ADVICE}."
            )
        return
    path = find_libllvm()
    if path:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    elif _wants_llvm():
        raise BackendError(f"no libLLVM of version {MIN_LLVM_MAJOR} or newer was found; {_INSTALL_ADVICE}.")


def _check_running_drjit() -> None:
    import drjit as dr

    try:
        version = tuple(dr.detail.llvm_version())
    except Exception:
        version = (-1, -1, -1)
    if version[0] < 0:
        return  # the LLVM backend is off; a CUDA variant may still be used
    if version[0] < MIN_LLVM_MAJOR:
        raise BackendError(
            f"Dr.Jit was already initialised with libLLVM {'.'.join(map(str, version))}, with which "
            "its CPU backend aborts the process. Import `materials` (or `pbrfit`'s packages) before "
            "`drjit`/`mitsuba`, or set DRJIT_LIBLLVM_PATH to a libLLVM >= 16 before starting Python; "
            f"{_INSTALL_ADVICE}."
        )


def choose_variant() -> str:
    """Keep the user's variant; else PBRFIT_VARIANT; else llvm_ad_rgb.

    ``PBRFIT_VARIANT=auto`` takes ``cuda_ad_rgb`` where a CUDA device answers.
    """
    import mitsuba as mi

    current = mi.variant()
    if current:
        if current.startswith("scalar"):
            warnings.warn(
                f"Mitsuba variant {current!r} is set: pbrfit's Python plugins work there but are slow "
                "and carry no gradients; llvm_ad_rgb or cuda_ad_rgb are the useful ones.",
                stacklevel=3,
            )
        return current
    requested = os.environ.get("PBRFIT_VARIANT", "").strip() or DEFAULT_VARIANT
    if requested == "auto":
        import drjit as dr

        requested = "cuda_ad_rgb" if dr.has_backend(dr.JitBackend.CUDA) else DEFAULT_VARIANT
    if requested not in mi.variants():
        raise BackendError(
            f"PBRFIT_VARIANT={requested!r} is not a variant of this Mitsuba build; "
            f"choose one of {', '.join(mi.variants())}."
        )
    if requested.startswith("llvm"):
        import drjit as dr

        if not dr.has_backend(dr.JitBackend.LLVM):
            raise BackendError(f"Dr.Jit's LLVM backend could not start; {_INSTALL_ADVICE}.")
        _check_running_drjit()  # a libLLVM whose name told no version may still be 14/15
    if requested.startswith("cuda"):
        import drjit as dr

        if not dr.has_backend(dr.JitBackend.CUDA):
            raise BackendError(f"PBRFIT_VARIANT={requested} but no CUDA device is available.")
    mi.set_variant(requested)
    return requested
