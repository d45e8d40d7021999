"""The demo's short fit: a procedural roughness map on a sphere, with a truth | fit | error strip.

``demo_fit(out_dir, seconds=60)`` fits a procedural roughness map on a
``gltf_pbr`` sphere under the procedural sky (no asset needed) and writes the
maps, ``loss.png``, the target/fit renders and a truth | fit | error strip
into ``out_dir``; it returns the section the demo's ``index.html`` shows.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import materials  # noqa: F401

from .config import config_from_dict
from .optimize import fit
from .resample import resize


def demo_scene() -> dict:
    """A sphere with a smooth procedural roughness map (truth) and a plain gold-ish base colour."""
    from scenes import procedural
    from scenes.images import bitmap_texture

    roughness = procedural.smooth_field(64, seed=4, low=0.15, high=0.8, frequency=2)
    return {"ball": {"type": "sphere",
                     "to_world": __import__("mitsuba").ScalarTransform4f().rotate([1, 0, 0], -90.0),
                     "bsdf": {"type": "gltf_pbr", "base_color": {"type": "rgb", "value": [0.9, 0.7, 0.35]},
                              "metallic": 1.0, "roughness": bitmap_texture(roughness, "linear", 1)}}}


def demo_config(seconds: float = 60) -> "FitConfig":  # noqa: F821
    return config_from_dict({
        "scene": {"scene_dict": demo_scene, "environment": "sky", "max_depth": 2},
        "target": {"views": 6, "resolution": 64, "spp": 64, "held_out": 1, "elevation": [-20, 50]},
        "fit": {"params": ["roughness"], "iterations": 100_000, "seconds": float(seconds), "spp": 4,
                "views_per_step": 3, "progress": False, "checkpoint_every": 50}})


def _strip(path: Path, truth, fitted, coverage):
    """truth | fit | |error| (seen texels), nearest-upsampled to the truth's size."""
    from scenes.images import write_data_png
    t = np.asarray(truth)[..., 0]
    f = resize(np.asarray(fitted), t.shape)[..., 0]
    seen = resize(np.asarray(coverage, np.float64), t.shape) > 0
    err = np.where(seen, np.abs(f - t), 0.0)
    write_data_png(path, np.concatenate([t, f, np.clip(4 * err, 0, 1)], axis=1))


def demo_fit(out_dir, seconds: float = 60) -> dict:
    """Run the short demo fit into ``out_dir``; return {"title", "images", "figures"} for the index page."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = fit(demo_config(seconds), out, overwrite=True)  # the demo owns its folder
    fp = result.params[0]
    _strip(out / "roughness_truth_fit_error.png", fp.truth, result.maps["roughness"], fp.coverage)
    p = result.report["params"]["roughness"]
    images = ["loss.png", "roughness_truth_fit_error.png"] + sorted(
        str(x.relative_to(out)) for x in (out / "renders").glob("*.png"))
    figures = {"roughness RMSE over seen texels": round(p.get("rmse_seen", float("nan")), 4),
               "roughness RMSE at start": round(p.get("rmse_initial") or float("nan"), 4),
               "seen fraction": round(p["seen_fraction"], 3), "steps": result.report["iterations"],
               "seconds": round(result.report["seconds"], 1),
               "held-out PSNR (dB)": {k: round(v, 2) for k, v in result.report["held_out_psnr"].items()},
               "status": result.status}
    return {"title": "Short fit: a roughness map on a gltf_pbr sphere (truth | fit | 4x error)",
            "images": images, "figures": figures, "page": "index.html"}


__all__ = ["demo_fit", "demo_scene", "demo_config"]
