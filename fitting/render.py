"""Loading and rendering scenes: clear errors, progress bars, passes that keep kernels cached.

Why passes: one ``mi.render`` call is one kernel over width × height × spp
lanes; splitting the samples into equal passes (different seeds, averaged)
bounds memory, gives a progress bar, and reuses the same compiled kernel for
every pass (same spp each time; the seed is an opaque value).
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
