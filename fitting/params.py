"""What is fitted and how: the scene's differentiable parameters, each mapped from an unconstrained variable.

A fitted parameter keeps an *unconstrained* latent array (numpy, float64) and
maps it into the physical range:

- ``sigmoid`` (default): ``p = lo + (hi - lo) / (1 + exp(-x))``. Every latent
  value is legal, so the optimiser never leaves the range and no clamp is
  sprinkled after a step; the price is a vanishing slope near the bounds,
  which Adam's per-variable normalisation largely absorbs.
- ``clamp``: ``p = x``, projected back into ``[lo, hi]`` after each step
  (projected gradient descent). Kept for comparison: a texel pushed onto a
  bound receives no further information from the clamp itself.

A map is fitted on a resolution ladder, coarse to fine (``start_resolution``
doubling up to the finest): the texture in the scene is set at the current
level's resolution, and between levels the latent is upsampled bilinearly.
The finest level is chosen so that each seen texel is observed by at least
``pixels_per_texel`` pixels on average (see ``choose_finest``): a map with
more texels than the views have pixels is over-parameterised and its
per-texel gradient is mostly noise.

Gradients come from Dr.Jit with respect to the *physical* texels (the scene
parameter); the chain rule through the mapping is applied here, in numpy.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .config import ConfigError

#: Physical ranges by short name; anything else defaults to [0, 1].
DEFAULT_RANGES = {
    "roughness": (0.0, 1.0), "metallic": (0.0, 1.0), "metalness": (0.0, 1.0), "base_color": (0.0, 1.0),
    "height": (0.0, 1.0), "occlusion": (0.0, 1.0), "specular": (0.0, 1.0), "diffuse": (0.0, 1.0),
    "reflectance": (0.0, 1.0), "shininess": (1.0, 256.0), "scale": (0.0, 10.0),
}
#: How strongly a unit change of the parameter shows in the image, relative to a colour or metallic:
#: roughness only reshapes reflections (a second-order effect), so a roughness texel needs 1/weight
#: times more pixel observations before a finer level is worth fitting.
#: Measured on WaterBottle: roughness error rose from 0.095 (32²) to 0.16 (64²), metallic fell to 0.11.
SIGNAL_WEIGHT = {"roughness": 0.25, "shininess": 0.25, "alpha": 0.25}
#: Parameters observable only up to a constant offset (their metric removes the mean).
OFFSET_INVARIANT = ("height",)

_GEOMETRY = re.compile(r"(vertex_|faces|to_world|position|to_uv|sampling|near_clip|far_clip|fov|size|crop)")


# ---------------------------------------------------------------- mappings
class Mapping:
    """Unconstrained latent <-> physical value in ``[lo, hi]``."""

    name = "base"

    def __init__(self, lo: float, hi: float):
        if not hi > lo:
            raise ValueError(f"a parameter range needs lo < hi, got [{lo}, {hi}]")
        self.lo, self.hi = float(lo), float(hi)

    def forward(self, x):
        raise NotImplementedError

    def inverse(self, p):
        raise NotImplementedError

    def slope(self, x):
        """d physical / d latent at ``x``."""
        raise NotImplementedError

    def project(self, x):
        """Bring a latent back into its legal set after a step (identity for sigmoid)."""
        return x


class SigmoidMapping(Mapping):
    name = "sigmoid"
    #: Values at the bounds are taken this fraction of the span inside (the sigmoid reaches them only at infinity).
    margin = 1e-4

    def forward(self, x):
        x = np.asarray(x, np.float64)
        return self.lo + (self.hi - self.lo) * 0.5 * (1.0 + np.tanh(0.5 * x))  # stable logistic

    def inverse(self, p):
        span = self.hi - self.lo
        t = (np.asarray(p, np.float64) - self.lo) / span
        t = np.clip(t, self.margin, 1.0 - self.margin)
        return np.log(t) - np.log1p(-t)

    def slope(self, x):
        s = 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, np.float64)))
        return (self.hi - self.lo) * s * (1.0 - s)


class ClampMapping(Mapping):
    name = "clamp"

    def forward(self, x):
        return np.clip(np.asarray(x, np.float64), self.lo, self.hi)

    def inverse(self, p):
        return np.clip(np.asarray(p, np.float64), self.lo, self.hi)

    def slope(self, x):
        return np.ones_like(np.asarray(x, np.float64))

    def project(self, x):
        return np.clip(x, self.lo, self.hi)


MAPPINGS = {"sigmoid": SigmoidMapping, "clamp": ClampMapping}


def make_mapping(name: str, lo: float, hi: float) -> Mapping:
    return MAPPINGS[name](lo, hi)


# ---------------------------------------------------------------- resampling
def _linear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) bilinear interpolation weights, texel centres at (i + 0.5) / n, edges clamped."""
    pos = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    pos = np.clip(pos, 0, n_in - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w1 = pos - i0
    m = np.zeros((n_out, n_in))
    np.add.at(m, (np.arange(n_out), i0), 1 - w1)
    np.add.at(m, (np.arange(n_out), i1), w1)
    return m


def _area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) box-filter weights: each output bin averages the input bins it overlaps."""
    edges_in = np.arange(n_in + 1) / n_in
    edges_out = np.arange(n_out + 1) / n_out
    lo = np.maximum(edges_out[:-1, None], edges_in[None, :-1])
    hi = np.minimum(edges_out[1:, None], edges_in[None, 1:])
    m = np.clip(hi - lo, 0, None)
    return m / m.sum(axis=1, keepdims=True)


def resize(image, shape) -> np.ndarray:
    """Resample ``image`` (H, W[, C]) to ``shape`` = (h, w): box average when shrinking, bilinear when growing."""
    image = np.asarray(image, np.float64)
    squeeze = image.ndim == 2
    if squeeze:
        image = image[..., None]
    h, w = int(shape[0]), int(shape[1])
    H, W = image.shape[:2]
    my = _area_matrix(H, h) if h < H else _linear_matrix(H, h)
    mx = _area_matrix(W, w) if w < W else _linear_matrix(W, w)
    tmp = (my @ image.reshape(H, -1)).reshape(h, W, -1)  # rows first, then columns: two matrix products
    out = np.einsum("ywc,xw->yxc", tmp, mx, optimize=True)
    return out[..., 0] if squeeze else out


def level_shape(resolution: int, full_shape) -> tuple[int, int]:
    """(h, w) for a ladder level: the longer side is ``resolution``, the aspect of ``full_shape`` is kept."""
    H, W = full_shape[:2]
    if H >= W:
        return resolution, max(2, int(round(resolution * W / H)))
    return max(2, int(round(resolution * H / W))), resolution


def ladder(start: int, finest: int) -> list[int]:
    """Resolutions doubling from ``start`` up to ``finest`` (included)."""
    levels = [min(start, finest)]
    while levels[-1] < finest:
        levels.append(min(levels[-1] * 2, finest))
    return levels


def choose_finest(counts_at, full_shape, start: int, pixels_per_texel: float, cap: int | None = None) -> int:
    """The finest power-of-two-ladder resolution the views constrain.

    ``counts_at(shape) -> (h, w)`` pixel observations per texel. A level is
    allowed while the seen texels get at least ``pixels_per_texel`` pixel
    observations each on average.
    """
    top = max(full_shape[:2]) if cap is None else min(cap, max(full_shape[:2]))
    best = min(start, top)
    for res in ladder(start, top):
        counts = counts_at(level_shape(res, full_shape))
        seen = np.count_nonzero(counts > 0)
        if seen == 0:
            break
        if counts.sum() / seen >= pixels_per_texel:
            best = res
        else:
            break
    return best


# ---------------------------------------------------------------- discovery
def differentiable_keys(params) -> list[str]:
    """Scene parameter keys flagged differentiable that describe materials (not geometry or cameras)."""
    import mitsuba as mi

    keys = []
    for key in params.keys():
        if params.flags(key) & mi.ParamFlags.NonDifferentiable.value:
            continue
        if _GEOMETRY.search(key.rsplit(".", 1)[-1]) or key.startswith("sensor"):
            continue
        keys.append(key)
    return keys


def short_name(key: str) -> str:
    """``obj.bsdf.roughness.data`` -> ``roughness``."""
    parts = key.split(".")
    if parts[-1] in ("data", "value") and len(parts) > 1:
        parts = parts[:-1]
    return parts[-1]


def resolve(name: str, params) -> list[str]:
    """The scene keys a config name stands for: the exact key, or keys ending in ``name.data``/``name.value``/``name``."""
    keys = differentiable_keys(params)
    if name in keys:
        return [name]
    found = [k for k in keys if k.endswith(f".{name}.data") or k.endswith(f".{name}.value")
             or k.endswith(f".{name}") or k == f"{name}.data" or k == f"{name}.value"]
    if not found:
        names = sorted({short_name(k) for k in keys})
        raise ConfigError(f"fit.params: the scene has no differentiable parameter {name!r}; it has: "
                          f"{', '.join(names) or '(none)'}")
    return found


# ---------------------------------------------------------------- the fitted parameter
@dataclass
class FittedParam:
    """One scene parameter under optimisation."""

    name: str
    key: str
    kind: str  # "map" (texture data), "constant" (one value per channel)
    channels: int
    mapping: Mapping
    full_shape: tuple  # (H, W, C) of the scene's texture; (C,) for a constant
    levels: list = field(default_factory=list)  # ladder resolutions (maps)
    level: int = 0
    latent: np.ndarray | None = None
    truth: np.ndarray | None = None
    value_type: str = "tensor"  # "tensor" (bitmap data), "float", "color"
    offset_invariant: bool = False
    #: Running average of the latent over the current level's steps (Polyak-Ruppert); None: not averaging.
    average: np.ndarray | None = None
    #: Steps taken at the current level (the average's warm-up).
    level_steps: int = 0
    #: The answer chosen by the held-out views so far (physical), or None (then the estimate is the answer).
    selected: np.ndarray | None = None

    @property
    def shape(self) -> tuple:
        if self.kind == "constant":
            return (self.channels,)
        return (*level_shape(self.levels[self.level], self.full_shape), self.channels)

    def initialise(self, value):
        """Set the latent from a physical value: a scalar, a per-channel list or an array (resampled)."""
        value = np.asarray(value, np.float64)
        target = self.shape
        if value.ndim == 0 or (value.ndim == 1 and len(self.shape) > 1):
            phys = np.broadcast_to(value, target).copy() if value.ndim == 0 else \
                np.broadcast_to(np.resize(value, self.channels), target).copy()
        elif self.kind == "constant":
            phys = value.reshape(-1, self.channels).mean(axis=0) if value.size != self.channels else value.ravel()
        else:
            if value.ndim == 2:
                value = value[..., None]
            phys = resize(value, target[:2])
            if phys.shape[2] != self.channels:
                phys = np.resize(phys[..., :1], target)
        self.latent = self.mapping.inverse(phys)
        self.average = None
        self.level_steps = 0

    def physical(self) -> np.ndarray:
        """The value the renders of the next step use (the optimiser's current iterate)."""
        return self.mapping.forward(self.latent)

    def estimate(self) -> np.ndarray:
        """The fit's answer: the averaged iterate where averaging is on, else the current one."""
        return self.mapping.forward(self.latent if self.average is None else self.average)

    def answer(self) -> np.ndarray:
        """What the fit returns: the held-out-selected map where there is one, else the estimate."""
        return self.estimate() if self.selected is None else self.selected

    def update_average(self, decay: float):
        """Fold the current latent into the running average (decay ramps up from 0 at a level's start)."""
        self.level_steps += 1
        if decay <= 0:
            self.average = None
            return
        d = min(decay, (self.level_steps - 1) / (self.level_steps + 4))
        self.average = self.latent.copy() if self.average is None else d * self.average + (1 - d) * self.latent

    def set_level(self, level: int):
        """Move to ladder ``level``, upsampling the latent bilinearly."""
        if self.kind != "map" or level == self.level:
            return
        self.level = level
        # The average carries over (upsampled): the answer stays smooth across the switch, while the new
        # level's first noisy steps would otherwise be all there is to report.
        self.latent = resize(self.latent, self.shape[:2])
        if self.average is not None:
            self.average = resize(self.average, self.shape[:2])

    def scene_value(self, physical=None):
        """The Dr.Jit value to put into the scene for ``physical`` (default: the current map)."""
        import mitsuba as mi

        phys = self.physical() if physical is None else physical
        if self.value_type == "tensor":
            if self.kind == "constant":  # a constant fitted into a texture: fill a 2x2 map
                phys = np.broadcast_to(phys, (2, 2, self.channels))
            return mi.TensorXf(np.ascontiguousarray(phys, np.float32))
        if self.value_type == "color":
            c = np.resize(np.asarray(phys, np.float32).ravel(), 3)
            return mi.Color3f(*[float(v) for v in c])
        return mi.Float(float(np.asarray(phys).ravel()[0]))

    def latent_gradient(self, grad_physical) -> np.ndarray:
        """Chain rule: d loss / d latent from d loss / d (scene value)."""
        g = np.asarray(grad_physical, np.float64)
        if self.kind == "constant":
            g = g.reshape(-1, self.channels).sum(axis=0) if g.size != self.channels else g.ravel()
        else:
            g = g.reshape(self.shape)
        return g * self.mapping.slope(self.latent)

    def full_resolution(self) -> np.ndarray:
        """The fit's answer at the scene texture's own resolution (for comparing with the truth)."""
        phys = self.estimate()
        if self.kind == "constant":
            return phys
        return resize(phys, self.full_shape[:2])


def _as_numpy(value) -> np.ndarray:
    import drjit as dr

    if hasattr(value, "numpy"):
        return np.asarray(value.numpy(), np.float64)
    return np.asarray(dr.detach(value), np.float64)


def build_params(names, params, settings) -> list[FittedParam]:
    """Resolve the configured names into ``FittedParam`` objects (truth = the scene's current values)."""
    import mitsuba as mi

    ranges = dict(DEFAULT_RANGES)
    ranges.update({k: tuple(v) for k, v in getattr(settings, "ranges", {}).items()})
    fitted = []
    for name in names:
        keys = resolve(name, params)
        for key in keys:
            value = params[key]
            short = short_name(key)
            lo, hi = ranges.get(short, ranges.get(name, (0.0, 1.0)))
            if isinstance(value, mi.TensorXf):
                truth = _as_numpy(value)
                if truth.ndim == 2:
                    truth = truth[..., None]
                channels = truth.shape[2]
                kind = "constant" if settings.representation == "constant" else "map"
                value_type = "tensor"
                full_shape = truth.shape
            else:
                if settings.representation == "map":
                    raise ConfigError(f"fit.params: {key} is a constant in this scene; give it a texture to fit a map")
                truth = _as_numpy(value).ravel()
                channels = truth.size
                kind = "constant"
                value_type = "color" if channels == 3 else "float"
                full_shape = (channels,)
            display = name if len(keys) == 1 else key.rsplit(".", 1)[0] if key.endswith((".data", ".value")) else key
            mapping = settings.mapping
            if mapping == "auto":
                mapping = "clamp" if short in OFFSET_INVARIANT else "sigmoid"
            fp = FittedParam(name=display, key=key, kind=kind, channels=channels,
                             mapping=make_mapping(mapping, lo, hi), full_shape=full_shape,
                             levels=[1], truth=truth, value_type=value_type,
                             offset_invariant=short in OFFSET_INVARIANT)
            fitted.append(fp)
    seen = set()
    for fp in fitted:
        if fp.key in seen:
            raise ConfigError(f"fit.params names {fp.key} twice")
        seen.add(fp.key)
    return fitted


def file_name(name: str) -> str:
    """A parameter name made safe as a file name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "param"


__all__ = ["Mapping", "SigmoidMapping", "ClampMapping", "make_mapping", "resize", "ladder", "level_shape",
           "choose_finest", "differentiable_keys", "resolve", "short_name", "FittedParam", "build_params",
           "file_name"]
