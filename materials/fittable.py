"""What a plugin's parameters are, for a fitter: physical range, colour or scalar, invisible offsets, companions.

A plugin declares its fittable parameters in a class attribute ``FITTABLE``,
a dict from the parameter's name (as in its ``traverse()``) to a ``Fittable``::

    class GltfPbrBSDF(mi.BSDF):
        FITTABLE = {"roughness": Fittable(0.0, 1.0, signal_weight=0.25),
                    "base_color": Fittable(0.0, 1.0, color=True)}

``fitting/`` reads only this table (through ``lookup``): it never recognises a
parameter by its name, so a new plugin that declares its table is fittable
without editing the fitter. Mitsuba's own plugins, which cannot carry the
attribute, are described in ``BUILTIN`` by their class name.

Fields:

- ``lo``, ``hi``: the physical range a fitted value is kept in.
- ``color``: an RGB colour (written as sRGB images) rather than a scalar or data map.
- ``offset_invariant``: renders do not change when a constant is added (a
  height: only its differences are seen), so a metric compares maps after
  removing their means, and a fitter steps it linearly.
- ``signal_weight``: how strongly a unit change shows in the image relative
  to a colour (1). Roughness only reshapes reflections, a second-order effect
  (0.25): a texel of it needs 1/weight times more pixel observations before a
  finer map resolution is worth fitting.
- ``relief``: it moves only the shading normal (a height, a normal map): under lights
  that do not move, an albedo fitted beside it can take up any relief's shading, so a
  fitter needs the renders' decisive preference before it keeps one
  (``fitting.select.relief_partners``).
- ``companion``: the name of a sibling parameter of the same plugin whose value
  must scale with the map's resolution (``bump``'s ``scale`` is per texel of
  ``height``): at a map ``w`` texels wide it is ``base * w / full_width``.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Fittable:
    lo: float = 0.0
    hi: float = 1.0
    color: bool = False
    offset_invariant: bool = False
    signal_weight: float = 1.0
    companion: str | None = None
    relief: bool = False

    def __post_init__(self):
        if not (self.hi > self.lo):
            raise ValueError(f"a fittable range needs lo < hi, got [{self.lo}, {self.hi}]")
        if not self.signal_weight > 0:
            raise ValueError(f"signal_weight must be positive, got {self.signal_weight}")


#: Mitsuba's own plugins, by ``class_name()``: what they expose to ``traverse()`` that a fit may change.
BUILTIN: dict[str, dict[str, Fittable]] = {
    "Principled": {"base_color": Fittable(color=True), "roughness": Fittable(signal_weight=0.25),
                   "metallic": Fittable(), "specular": Fittable(), "anisotropic": Fittable(),
                   "sheen": Fittable(), "clearcoat": Fittable(), "spec_trans": Fittable()},
    "SmoothDiffuse": {"reflectance": Fittable(color=True)},
    "RoughConductor": {"alpha": Fittable(0.0, 1.0, signal_weight=0.25),
                       "specular_reflectance": Fittable(color=True)},
    "RoughPlastic": {"alpha": Fittable(0.0, 1.0, signal_weight=0.25),
                     "diffuse_reflectance": Fittable(color=True)},
    "SmoothConductor": {"specular_reflectance": Fittable(color=True)},
}

#: What an undeclared parameter is taken to be: a [0, 1] scalar (the fitter warns that it guessed).
DEFAULT = Fittable()


def table_of(owner) -> dict[str, Fittable]:
    """The ``FITTABLE`` table of a plugin object (Python plugins) or of its Mitsuba class (``BUILTIN``)."""
    table = getattr(type(owner), "FITTABLE", None)
    if table is not None:
        return dict(table)
    name = owner.class_name() if hasattr(owner, "class_name") else type(owner).__name__
    return dict(BUILTIN.get(name, {}))


def lookup(owner, name: str) -> Fittable | None:
    """The declaration of parameter ``name`` of plugin object ``owner``, or None where it declares none."""
    return table_of(owner).get(name)


__all__ = ["Fittable", "BUILTIN", "DEFAULT", "table_of", "lookup"]
