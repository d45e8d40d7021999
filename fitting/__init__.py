"""pbrfit's inverse rendering: recover material maps from target renders.

``fit(config) -> FitResult`` with ``config = load_config("fit.toml")``; the
parts (problem, parameters, latents, step, state, outputs) are separate
modules, and ``fitting/optimize.py`` is the short loop over them. See
docs/fitting.md and docs/architecture.md.
"""
import materials  # noqa: F401  (first: Dr.Jit's libLLVM and the variant)

from .config import ConfigError, FitConfig, FitSettings, SceneConfig, TargetConfig, config_from_dict, load_config
from .optimize import FitResult, fit
from .problem import Problem
from .state import FitError


def demo_fit(out_dir, seconds: float = 60) -> dict:
    """A short fit on a procedural scene, for ``pbrfit demo``; see ``fitting.demo_fit.demo_fit``."""
    from .demo_fit import demo_fit as _demo

    return _demo(out_dir, seconds=seconds)


__all__ = ["fit", "FitConfig", "FitSettings", "SceneConfig", "TargetConfig", "FitResult", "FitError",
           "ConfigError", "Problem", "load_config", "config_from_dict", "demo_fit"]
