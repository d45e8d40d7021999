"""What each preset option accepts, checked before anything is built.

Every preset declares one rule per option (``@register(name, course, rules)``).
``scenes.preset`` checks each override against its rule before calling the
builder, so that a mistake is one ``ValueError`` naming the option
(``roughness: must be a number in [0, 1], got nan``), and an option that sizes
memory (an image size, a sphere count) is refused above its bound before a
single texel or shape is allocated. The rules also write each option's limits
into the preset reference (``docs/make_reference.py``).

Values come from Python callers, TOML configs and ``pbrfit render --set``
(already parsed into numbers, booleans, tuples and text), so a rule accepts
what those give (tuples or lists, ints or floats) and nothing else: a boolean
is never a number, a number is never a boolean, and NaN or infinity is never
in range.
"""
from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass

import numpy as np

#: The largest image side, and the most pixels an image may have: a 4096 x 4096 render of the
#: ``skybox`` preset peaked at 0.8 GiB of memory (docs/reliability.md), and memory grows with pixels.
MAX_SIDE = 8192
MAX_PIXELS = 4096 * 4096
#: Samples per pixel: passes keep memory flat in spp, but time grows with it; 65536 spp is already
#: hours at 256 x 256 on a small CPU, and more is never needed for a course picture.
MAX_SPP = 65536


def _shown(value) -> str:
    """The value as a user typed it: text quoted, numbers plain."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    return repr(value) if isinstance(value, str) else str(value)


def _is_real(value) -> bool:
    """A plain number (int or float, numpy's included), but never a boolean."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _is_path(value) -> bool:
    return isinstance(value, (str, os.PathLike))


def _number(x: float) -> str:
    """Whole bounds in full (a seed's 4294967295, not 4.29497e+09), others short."""
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def _as_sequence(value):
    """A 1-D numpy array as a list (Python callers give those for colours and points); anything else as is."""
    return value.tolist() if isinstance(value, np.ndarray) and value.ndim == 1 else value


def _span(lo: float, hi: float, lo_open: bool = False) -> str:
    return f"{'(' if lo_open else '['}{_number(lo)}, {_number(hi)}]"


class Rule:
    """One option's check: ``check(name, value)`` returns the value or raises a one-line ValueError."""

    def check(self, name: str, value):
        raise NotImplementedError

    def describe(self) -> str:
        """The accepted values, in words, for the reference."""
        raise NotImplementedError

    def refuse(self, name: str, value):
        raise ValueError(f"{name}: must be {self.describe()}, got {_shown(value)}")


@dataclass(frozen=True)
class Number(Rule):
    """A finite number in [lo, hi] (or (lo, hi] with ``lo_open``); ``integer`` for counts."""

    lo: float
    hi: float
    integer: bool = False
    lo_open: bool = False

    def check(self, name, value):
        if not _is_real(value) or (self.integer and not isinstance(value, numbers.Integral)):
            self.refuse(name, value)
        number = float(value)
        below = number <= self.lo if self.lo_open else number < self.lo
        if not math.isfinite(number) or below or number > self.hi:
            self.refuse(name, value)
        return int(value) if self.integer else number

    def describe(self):
        kind = "a whole number" if self.integer else "a number"
        return f"{kind} in {_span(self.lo, self.hi, self.lo_open)}"


@dataclass(frozen=True)
class Flag(Rule):
    """true or false, nothing else (``lit=maybe`` or ``lit=1`` is a mistake, not a guess)."""

    def check(self, name, value):
        if not isinstance(value, (bool, np.bool_)):
            self.refuse(name, value)
        return bool(value)

    def describe(self):
        return "true or false"


@dataclass(frozen=True)
class Choice(Rule):
    """One of a few words."""

    choices: tuple

    def check(self, name, value):
        if not isinstance(value, str) or value not in self.choices:
            self.refuse(name, value)
        return value

    def describe(self):
        return "one of " + ", ".join(self.choices)


@dataclass(frozen=True)
class Colour(Rule):
    """A number or an RGB triple with every component in [lo, hi]; with ``image``, also an image or texture."""

    lo: float = 0.0
    hi: float = 1.0
    image: bool = False

    def check(self, name, value):
        if self.image and (_is_path(value) or isinstance(value, (np.ndarray, dict))):
            return _checked_image(self, name, value)
        components = [value] if _is_real(value) else _as_sequence(value)
        if not (isinstance(components, (tuple, list)) and len(components) in (1, 3)
                and all(_is_real(c) and math.isfinite(float(c)) and self.lo <= float(c) <= self.hi
                        for c in components)):
            self.refuse(name, value)
        # Always a triple: the builders take one (a grey number is the same value in each channel).
        return tuple(float(c) for c in components) * (3 if len(components) == 1 else 1)

    def describe(self):
        text = f"a number or an R,G,B triple in {_span(self.lo, self.hi)}"
        return text + ", or an image file" if self.image else text


@dataclass(frozen=True)
class Point(Rule):
    """A position x,y,z of finite coordinates within ``extent`` of the origin (the scenes span a few units)."""

    extent: float = 1000.0

    def check(self, name, value):
        value = _as_sequence(value)
        if not (isinstance(value, (tuple, list)) and len(value) == 3
                and all(_is_real(c) and math.isfinite(float(c)) and abs(float(c)) <= self.extent for c in value)):
            self.refuse(name, value)
        return tuple(float(c) for c in value)

    def describe(self):
        return f"a point x,y,z with coordinates in {_span(-self.extent, self.extent)}"


@dataclass(frozen=True)
class Image(Rule):
    """An image file (or, from Python, a finite (H, W[, C]) array); its contents are checked when read."""

    what: str = "an image file"
    arrays: bool = True

    def check(self, name, value):
        if _is_path(value) or (self.arrays and isinstance(value, np.ndarray)):
            return _checked_image(self, name, value)
        self.refuse(name, value)

    def describe(self):
        return self.what


def _checked_image(rule: Rule, name: str, value):
    if _is_path(value) and not os.fspath(value).strip():
        rule.refuse(name, value)
    if isinstance(value, np.ndarray):
        if value.ndim not in (2, 3) or not np.issubdtype(value.dtype, np.number):
            raise ValueError(f"{name}: an image array must be (H, W) or (H, W, C) numbers, got {_shown(value)}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name}: the image array holds NaN or infinite values")
    return value


@dataclass(frozen=True)
class Size(Rule):
    """An image size: WIDTHxHEIGHT text, a (w, h) pair or one side, bounded in sides and in pixels."""

    def check(self, name, value):
        return parse_size(value, name)

    def describe(self):
        return (f"WIDTHxHEIGHT, each side in [1, {MAX_SIDE}], at most {MAX_PIXELS:,} pixels "
                f"({math.isqrt(MAX_PIXELS)}x{math.isqrt(MAX_PIXELS)})")


def parse_size(size, name: str = "size") -> tuple[int, int]:
    """(w, h), "WxH" or an int -> (w, h) within the bounds; a ValueError naming ``name`` otherwise."""
    shape = f"{name}: must look like WIDTHxHEIGHT (e.g. 256x256), got {_shown(size)}"
    if isinstance(size, str):
        parts = size.lower().split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise ValueError(shape)
        size = (int(parts[0]), int(parts[1]))
    elif _is_real(size) and isinstance(size, numbers.Integral):
        size = (int(size), int(size))
    if not (isinstance(size, (tuple, list)) and len(size) == 2
            and all(_is_real(v) and isinstance(v, numbers.Integral) for v in size)):
        raise ValueError(shape)
    w, h = (int(v) for v in size)
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise ValueError(f"{name}: must be between 1x1 and {MAX_SIDE}x{MAX_SIDE}, got {w}x{h}")
    if w * h > MAX_PIXELS:
        side = math.isqrt(MAX_PIXELS)
        raise ValueError(f"{name}: {w}x{h} is {w * h:,} pixels, more than the limit of {MAX_PIXELS:,} "
                         f"({side}x{side})")
    return w, h


@dataclass(frozen=True)
class Optional(Rule):
    """``None`` (the option's default meaning, e.g. no extra light) or what ``rule`` accepts."""

    rule: Rule
    none_means: str

    def check(self, name, value):
        return None if value is None else self.rule.check(name, value)

    def describe(self):
        return f"{self.rule.describe()}, or none ({self.none_means})"


#: Rules shared by every preset.
SIZE = Size()
SPP = Number(1, MAX_SPP, integer=True)
LIGHT = Point()
#: The seed of a render: Mitsuba's samplers take a 32-bit unsigned seed.
SEED = Number(0, 2**32 - 1, integer=True)
#: A perspective camera's field of view in degrees: 0 and 180 are degenerate (Mitsuba refuses them).
FOV = Number(0.01, 179.0)


def check_options(preset: str, rules: dict, overrides: dict) -> dict:
    """The overrides, each checked against its rule (a preset without a rule for an option is a bug)."""
    checked = {}
    for name, value in overrides.items():
        if name not in rules:
            raise KeyError(f"preset {preset!r} declares no rule for its option {name!r}")
        checked[name] = rules[name].check(name, value)
    return checked
