"""pbrfit's inverse rendering: recover material maps from target renders.

``fit(config) -> FitResult`` with ``config = load_config("fit.toml")``, and ``open_fit(config, folder)`` for a
finished fit as its folder holds it (``fitting.optimize.open_fit``); the
parts (problem, parameters, latents, step, state, outputs) are separate
modules, and ``fitting/optimize.py`` is the short loop over them. See
docs/fitting.md and docs/architecture.md.
"""
try:
    import materials  # noqa: F401  (first: Dr.Jit's libLLVM and the variant)
except Exception as _error:  # materials.BackendError: no usable libLLVM, a bad PBRFIT_VARIANT, no GPU
    # The package stays importable so that `pbrfit --help` works and `pbrfit` reports the problem
    # in one line (fitting.cli.main imports materials again and catches it). The library names
    # below raise the problem itself when first used (__getattr__).
    _startup_error = _error
else:
    _startup_error = None
    from .config import ConfigError, FitConfig, FitSettings, SceneConfig, TargetConfig, config_from_dict, load_config
    from .optimize import FitResult, fit, open_fit
    from .problem import Problem
    from .state import FitError

_LIBRARY = {"ConfigError": "config", "FitConfig": "config", "FitSettings": "config", "SceneConfig": "config",
            "TargetConfig": "config", "config_from_dict": "config", "load_config": "config",
            "FitError": "state", "FitResult": "optimize", "fit": "optimize", "open_fit": "optimize",
            "Problem": "problem"}


def __getattr__(name):
    """The library's names when ``materials`` could not start at import: retried, or its error raised."""
    if name not in _LIBRARY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import materials  # noqa: F401  (raises the start-up problem, e.g. BackendError, to the caller)
    from importlib import import_module

    return getattr(import_module(f".{_LIBRARY[name]}", __name__), name)


def demo_fit(out_dir, seconds: float = 60) -> dict:
    """A short fit on a procedural scene, for ``pbrfit demo``; see ``fitting.demo_fit.demo_fit``."""
    from .demo_fit import demo_fit as _demo

    return _demo(out_dir, seconds=seconds)


__all__ = ["fit", "open_fit", "FitConfig", "FitSettings", "SceneConfig", "TargetConfig", "FitResult", "FitError",
           "ConfigError", "Problem", "load_config", "config_from_dict", "demo_fit"]
