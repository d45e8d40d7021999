"""``mi.load_dict`` for scene builders and renderers: one-line errors, and no nested construction.

Two things go wrong with a bare ``mi.load_dict``:

- Mitsuba wraps an error raised in a Python plugin's constructor (a texture out
  of range, an unreadable file) into a ``RuntimeError`` carrying a formatted
  traceback; users should see the one line that names their file or parameter,
  so the plugin's ``AssetError`` or ``ValueError`` is raised again as itself.
- Its parallel loader builds the plugins as tasks of a thread pool; a Python
  plugin that waits inside its constructor (``mi.traverse``, a Dr.Jit
  evaluation) lets its thread run the next pending task on the same stack, so
  that a scene of a few hundred Python-plugin BSDFs (``pbr_spheres`` with
  ``count=20``: 400) nests their constructors until Python's recursion limit
  (a ``RecursionError`` about one run in two). Python plugins hold the GIL
  anyway, so loading serially costs little: 1024 ``gltf_pbr`` spheres load in
  0.3 s (docs/reliability.md).
"""
from __future__ import annotations

import re

from .errors import AssetError

_PLUGIN_ERROR = re.compile(r"^(AssetError|ValueError|BackendError): (.+)$", re.MULTILINE)


def load_dict(description: dict):
    """``mi.load_dict(description)``, serially, with a plugin's ``AssetError``/``ValueError`` raised as itself."""
    import mitsuba as mi

    try:
        return mi.load_dict(description, parallel=False)
    except RuntimeError as exc:
        matches = _PLUGIN_ERROR.findall(str(exc))
        if not matches:
            raise
        kind, message = matches[-1]
        if kind == "AssetError":
            path, _, problem = message.partition(": ")
            raise AssetError(path, problem) from None
        raise ValueError(message) from None
