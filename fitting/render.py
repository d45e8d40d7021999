"""Loading and rendering scenes: clear errors, progress bars, passes that keep kernels cached.

Why passes: one ``mi.render`` call is one kernel over width × height × spp
lanes; splitting the samples into equal passes (different seeds, averaged)
bounds memory, gives a progress bar, and reuses the same compiled kernel for
every pass (same spp each time; the seed is an opaque value).

Denoising (``denoise``, ``render_denoised``) is for display images only (the demo's
gallery, ``pbrfit render --denoise``): Intel Open Image Denoise on the CPU, guided by
albedo and normal buffers from Mitsuba's ``aov`` integrator.
"""
from __future__ import annotations

import time

import numpy as np


def load_scene(scene):
    """A scene dict loaded by ``scenes.loader.load_dict`` (a plugin's error as one line); a loaded scene as is."""
    from scenes.loader import load_dict

    return load_dict(scene) if isinstance(scene, dict) else scene


def _pass_spp(total: int, limit: int = 16) -> int:
    """The largest divisor of ``total`` not above ``limit``: every pass the same size, one kernel."""
    for candidate in range(min(limit, total), 0, -1):
        if total % candidate == 0:
            return candidate
    return 1


#: Samples per render pass (pixels x spp): passes keep the memory bounded and the progress bar moving, but
#: each costs a kernel launch, so a small image takes many samples per pass (one pixel at 32768 spp took
#: 48 s in 2048 passes of 16, and under a second in one).
PASS_SAMPLES = 1 << 22


def render(scene, spp: int | None = None, seed: int = 0, progress: bool = True, desc: str = "render",
           pass_limit: int | None = None) -> np.ndarray:
    """Render ``scene`` (dict or ``mi.Scene``) to a linear float32 (H, W, C) array.

    ``spp`` defaults to the sensor's sampler; passes of at most ``pass_limit`` spp
    (default: ``PASS_SAMPLES`` samples per pass, at least 16 spp). A progress bar appears when the
    render takes more than a second. Raises ``ValueError`` for an ``spp`` or a ``seed`` out of range
    (``scenes.presets.options``: spp in [1, 65536], seed in [0, 2**32 - 1]), and if the image holds
    NaN or infinite values (a bug or a broken input, never silently written).
    """
    import drjit as dr
    import mitsuba as mi
    from tqdm import tqdm

    from scenes.presets.options import SEED, SPP

    # Checked before loading: spp 0 would silently mean the default, a negative seed fails deep in Dr.Jit.
    spp = None if spp is None else SPP.check("spp", spp)
    seed = SEED.check("seed", seed)
    scene = load_scene(scene)
    sensor = scene.sensors()[0]
    total = spp or int(sensor.sampler().sample_count())
    if pass_limit is None:
        width, height = (int(v) for v in sensor.film().crop_size())
        pass_limit = max(16, PASS_SAMPLES // max(1, width * height))
    per_pass = _pass_spp(total, pass_limit)
    passes = total // per_pass
    accumulated = None
    with tqdm(total=total, desc=desc, unit="spp", delay=1.0, disable=not progress, leave=False) as bar:
        for index in range(passes):
            # Each pass its own seed; wrapped so that a seed near 2**32 stays a valid 32-bit seed.
            image = mi.render(scene, spp=per_pass, seed=(seed + index) % 2**32)
            dr.eval(image)
            accumulated = image if accumulated is None else accumulated + image
            bar.update(per_pass)
    result = np.array(accumulated / passes, dtype=np.float32)
    if not np.all(np.isfinite(result)):
        bad = int(np.sum(~np.isfinite(result)))
        raise ValueError(f"the render has {bad} NaN or infinite values; refusing to return it")
    return result


def timed_render(scene, spp: int, seed: int = 0) -> tuple[np.ndarray, float]:
    """Render once to compile, then time a second render (kernel compilation excluded)."""
    import drjit as dr
    import mitsuba as mi

    scene = load_scene(scene)
    dr.eval(mi.render(scene, spp=spp, seed=seed + 1000))
    dr.sync_thread()
    start = time.perf_counter()
    image = mi.render(scene, spp=spp, seed=seed)
    dr.eval(image)
    dr.sync_thread()
    return np.array(image, dtype=np.float32), time.perf_counter() - start


# ----------------------------------------------------------------------------- denoising (display images only)
class DenoiseError(ValueError):
    """The denoiser is missing or failed. A ValueError, so that the command line reports it as one line."""


#: Samples per pixel of the albedo and normal buffers the denoiser is guided by (cheap: one bounce, no lighting).
AUX_SPP = 16


def denoise(image, albedo=None, normal=None) -> np.ndarray:
    """Intel Open Image Denoise (``pyoidn``, on the CPU) on a linear HDR image (H, W, 3 or 4); alpha is kept.

    For pictures a person looks at: never for a fit's targets or anything measured, since the
    denoiser's output is a prediction, not an estimate whose error is known. ``albedo`` (in [0, 1])
    and ``normal`` (in [-1, 1]), (H, W, 3) each, guide it to keep texture and geometry edges.
    """
    try:
        import pyoidn
    except ImportError as exc:
        raise DenoiseError(f"denoise: Intel Open Image Denoise is not available ({exc}); "
                           "install the pyoidn package") from None
    image = np.asarray(image, np.float32)
    colour = np.ascontiguousarray(np.maximum(image[..., :3], 0.0))  # HDR input must be non-negative
    guides = [None if g is None else np.ascontiguousarray(np.asarray(g, np.float32)[..., :3]) for g in (albedo, normal)]
    if guides[0] is not None:
        guides[0] = np.clip(guides[0], 0.0, 1.0)
    if guides[1] is not None:
        guides[1] = np.clip(guides[1], -1.0, 1.0)
    try:
        result = pyoidn.denoise(colour, guides[0], guides[1], hdr=True)
    except Exception as exc:  # the library's own failure (a broken install, an unsupported CPU)
        raise DenoiseError(f"denoise: Intel Open Image Denoise failed ({exc.__class__.__name__}: {exc})") from None
    result = np.asarray(result, np.float32)
    if result.shape != colour.shape or not np.all(np.isfinite(result)):
        raise DenoiseError("denoise: Intel Open Image Denoise returned an unusable image")
    return np.concatenate([result, image[..., 3:]], axis=2) if image.shape[2] > 3 else result


def auxiliary_buffers(scene, spp: int = AUX_SPP, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(albedo, shading normal) of the first visible surface, from Mitsuba's ``aov`` integrator."""
    import drjit as dr
    import mitsuba as mi

    scene = load_scene(scene)
    aov = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,normal:sh_normal"})
    buffers = mi.render(scene, integrator=aov, spp=spp, seed=seed)
    dr.eval(buffers)
    buffers = np.array(buffers, dtype=np.float32)
    return buffers[..., 0:3], buffers[..., 3:6]


def denoise_rendered(scene, image, seed: int = 0) -> np.ndarray:
    """``image`` (a render of ``scene``) denoised, guided by the scene's albedo and normal buffers."""
    albedo, normal = auxiliary_buffers(scene, seed=seed + 7919)  # another seed: the guides' noise is independent
    return denoise(image, albedo, normal)


def render_denoised(scene, spp: int | None = None, seed: int = 0, progress: bool = True,
                    desc: str = "render") -> np.ndarray:
    """``render`` for display: the image denoised (``denoise_rendered``); never for what a fit measures."""
    scene = load_scene(scene)
    return denoise_rendered(scene, render(scene, spp=spp, seed=seed, progress=progress, desc=desc), seed)
