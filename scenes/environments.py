"""One resolver for environment lights, and one model-in-a-skybox scene.

``environment(source)`` turns what a user names as an environment into a Mitsuba emitter
dict, by one set of rules shared by the presets (``skybox=...``), the ``pbrfit render``
command (``--skybox``/``--env``) and the fitter (``scene.environment`` in a fit config):

- a procedural sky's name (``SKIES``): ``"sky"``, the structured equirectangular sky that
  fits light their scenes with (``procedural.procedural_environment``: two sun-like lobes and
  horizon stripes, so that roughness shows), or ``"cube_sky"``, the sunny cube-map sky of the
  course's skybox scenes (``procedural.sky_cube_faces``: a gradient and a small sun disc);
- ``None``: the caller's default sky (``"cube_sky"`` for the presets);
- a folder: a six-face cube map (``cubemap``'s ``folder``), its face files checked by name now;
- an image whose width is twice its height (or a ``.hdr`` file): an equirectangular ``envmap``;
- any other image: that image on all six cube faces (the course's parrot ``pic.png``).

A path that does not exist raises ``AssetError`` naming it.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from materials.cubefaces import FACES, check_folder_faces

from . import procedural
from .errors import AssetError
from .images import read_image


def _structured_sky(scale: float, size: int | None) -> dict:
    import mitsuba as mi

    image = procedural.procedural_environment(256 if size is None else int(size))
    return {"type": "envmap", "bitmap": mi.Bitmap(image), "scale": float(scale)}


def _cube_sky(scale: float, size: int | None) -> dict:
    import mitsuba as mi

    faces = procedural.sky_cube_faces(128 if size is None else int(size))
    return {"type": "cubemap", "scale": float(scale),
            **{key: mi.Bitmap(np.ascontiguousarray(faces[key], dtype=np.float32)) for key in FACES}}


#: The procedural skies by name: name -> (build(scale, size) -> emitter dict, what it is).
SKIES = {
    "sky": (_structured_sky, "structured equirectangular sky (two sun-like lobes, horizon stripes); the fits' light"),
    "cube_sky": (_cube_sky, "sunny cube-map sky (blue gradient, a small sun disc); the skybox presets' default"),
}
#: Image files Mitsuba's ``envmap`` reads itself (pbrfit's reader has no Radiance HDR decoder).
_MITSUBA_ONLY_SUFFIXES = (".hdr", ".rgbe")


def environment(source=None, scale: float = 1.0, *, default: str = "cube_sky", sky_size: int | None = None) -> dict:
    """The emitter dict for ``source`` (see the module docstring); ``scale`` multiplies its radiance.

    ``sky_size``: the resolution of a procedural sky (equirectangular width for ``"sky"``, 256;
    face size for ``"cube_sky"``, 128).
    """
    if source is None:
        source = default
    if isinstance(source, str) and source in SKIES:
        build, _ = SKIES[source]
        return build(scale, sky_size)
    path = Path(os.fspath(source)).expanduser()
    if path.is_dir():
        check_folder_faces(path)  # names only: the emitter decodes the faces when the scene loads
        return {"type": "cubemap", "folder": str(path), "scale": float(scale)}
    if not path.exists():
        raise AssetError(path, f"no such environment: give a sky name ({', '.join(SKIES)}), a cube-map folder "
                               "or an image file")
    if path.suffix.lower() in _MITSUBA_ONLY_SUFFIXES:
        return {"type": "envmap", "filename": str(path), "scale": float(scale)}
    return _image_environment(read_image(path, "srgb"), scale)


def _image_environment(image: np.ndarray, scale: float) -> dict:
    """An equirectangular ``envmap`` for a 2:1 image, else the image on all six cube faces."""
    import mitsuba as mi

    rgb = np.ascontiguousarray(image[..., :1].repeat(3, axis=2) if image.shape[2] < 3 else image[..., :3])
    h, w = rgb.shape[:2]
    if w == 2 * h:
        return {"type": "envmap", "bitmap": mi.Bitmap(rgb), "scale": float(scale)}
    face = mi.Bitmap(rgb)
    return {"type": "cubemap", "scale": float(scale), **{key: face for key in FACES}}


def model_in_skybox(model, skybox=None, *, size=(512, 512), spp: int = 64, normalize: bool = False,
                    auto_camera=None) -> dict:
    """A glTF/GLB model lit by, and seen in front of, a skybox (``environment(skybox)``).

    The model's own environment (a white sky when it has no light) gives way to the skybox,
    the ``"cube_sky"`` by default, so that its reflections show something. ``normalize`` fits
    the model in a unit box; ``auto_camera`` frames it (None: only when it has no camera).
    """
    from .gltf import load_gltf

    scene = load_gltf(model, normalize=normalize, auto_camera=auto_camera, resolution=size, spp=spp,
                      environment=None)
    scene["environment"] = environment(None if skybox is None else str(skybox))
    return scene


__all__ = ["SKIES", "environment", "model_in_skybox"]
