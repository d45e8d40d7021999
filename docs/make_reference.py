"""Regenerate docs/plugins.md and docs/presets.md from the code's docstrings.

    python docs/make_reference.py          # rewrite both files
    python docs/make_reference.py --check  # exit 1 if either is out of date (the tests run this)
"""
from __future__ import annotations

import inspect
import sys
from importlib import import_module
from pathlib import Path

import materials
from scenes.presets import PRESETS

HERE = Path(__file__).resolve().parent


def plugins_markdown() -> str:
    parts = ["# Plugin reference\n",
             "Generated from the plugin modules' docstrings by `docs/make_reference.py`; do not edit by hand.\n",
             "Import `materials` to register them all. The mirror of the course is Mitsuba's own `conductor` "
             "with `material=\"none\"`, and emission is Mitsuba's `area` emitter with a textured `radiance`.\n"]
    for name in materials.PLUGINS:
        module = import_module(f"materials.{name}")
        doc = inspect.getdoc(module) or "(no docstring)"
        parts.append(f"## `{name}`\n\n{doc}\n")
    return "\n".join(parts)


def presets_markdown() -> str:
    parts = ["# Presets\n",
             "Generated from `scenes/presets/` by `docs/make_reference.py`; do not edit by hand.\n",
             "`scenes.preset(name, **options)` returns a Mitsuba scene dict; `pbrfit render NAME` renders it. "
             "Every preset runs with no asset on disk; image options take a file path (or an array).\n",
             "Each option lists its default and what it accepts (`scenes/presets/options.py`); anything else, "
             "NaN and infinity included, is refused in one line naming the option before the scene is built "
             "(see `docs/reliability.md`). Sizes and counts are bounded so that a render fits in memory.\n"]
    for entry in PRESETS.values():
        doc = inspect.getdoc(entry.build) or ""
        options = "\n".join(f"- `{k}` = `{v!r}`: {entry.rules[k].describe()}" for k, v in entry.options.items())
        parts.append(f"## `{entry.name}` ({entry.course})\n\n{doc}\n\nOptions:\n\n{options}\n")
    return "\n".join(parts)


def main(argv) -> int:
    outputs = {HERE / "plugins.md": plugins_markdown(), HERE / "presets.md": presets_markdown()}
    if "--check" in argv:
        stale = [p.name for p, text in outputs.items() if not p.exists() or p.read_text() != text]
        if stale:
            print(f"out of date: {', '.join(stale)}; run python docs/make_reference.py")
            return 1
        return 0
    for path, text in outputs.items():
        path.write_text(text)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
