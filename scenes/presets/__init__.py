"""The course's scenes as named presets: ``scenes.preset(name, **overrides) -> scene dict``.

Each preset is a function registered under its name with ``@register``; its
keyword arguments are the overrides it accepts (asset paths, colours, size,
spp, ...), each with a rule of what it accepts (``options.py``), checked
before the preset builds anything, and its docstring says what it shows. Every preset runs with no asset
on disk; real course assets are passed as file paths. Presets of the texture
course (TP8) are in ``texture_course.py``, those of the PBR course (TP9) in
``pbr_course.py``.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable

from .options import Rule, check_options


@dataclass(frozen=True)
class Preset:
    name: str
    course: str  # e.g. "TP8 level 1"
    build: Callable[..., dict]
    rules: dict[str, Rule]

    @property
    def summary(self) -> str:
        return (inspect.getdoc(self.build) or "").split("\n")[0]

    @property
    def options(self) -> dict:
        """The overrides this preset takes, with their defaults."""
        return {name: p.default for name, p in inspect.signature(self.build).parameters.items()
                if p.kind is p.KEYWORD_ONLY or p.kind is p.POSITIONAL_OR_KEYWORD}


PRESETS: dict[str, Preset] = {}


def register(name: str, course: str, rules: dict[str, Rule]):
    """Decorator: register ``build(**overrides) -> dict`` as preset ``name``, ``rules`` checking its options."""

    def decorate(build):
        entry = Preset(name, course, build, rules)
        missing = sorted(set(entry.options) ^ set(rules))
        if missing:  # a programming mistake, caught when the module is imported
            raise TypeError(f"preset {name!r}: options and rules differ on {', '.join(missing)}")
        PRESETS[name] = entry
        return build

    return decorate


def preset(name: str, **overrides) -> dict:
    """The Mitsuba scene dict of preset ``name``, with ``overrides`` applied.

    Raises ``ValueError`` for an unknown name, an option the preset does not
    take or a value its rule refuses (naming the option; nothing is built
    then), and ``scenes.AssetError`` for an unreadable asset.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of: {', '.join(sorted(PRESETS))}")
    entry = PRESETS[name]
    unknown = sorted(set(overrides) - set(entry.options))
    if unknown:
        raise ValueError(f"preset {name!r} takes no option {', '.join(map(repr, unknown))}; "
                         f"its options are: {', '.join(entry.options)}")
    return entry.build(**check_options(name, entry.rules, overrides))


def preset_names() -> list[str]:
    return list(PRESETS)


from . import texture_course, pbr_course  # noqa: E402,F401  (register the presets)

__all__ = ["PRESETS", "Preset", "preset", "preset_names", "register"]
