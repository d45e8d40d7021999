"""The cube-map face table and the reading of face images: one definition for the whole project.

Why here, in ``materials``: the ``cubemap`` emitter needs the table at load time (its seam halo
and sampling distribution) and reads the faces' files; the scene builders need the same table
(``scenes.procedural``'s sky faces, the presets' environments). Layers import downward only, so
the one copy lives in the lowest layer that needs it. Numpy only, apart from accepting
``mi.Bitmap``/``mi.TensorXf`` faces (the Dr.Jit twin of the table is in ``cubemap.py``).

The table is OpenGL's (GL_TEXTURE_CUBE_MAP, world +Y up): for a direction d the major axis picks
the face and (sc, tc, ma) = +X: (-z, -y, x), -X: (z, -y, x), +Y: (x, z, y), -Y: (x, -z, y),
+Z: (x, -y, z), -Z: (-x, -y, z); s = (sc/|ma| + 1)/2 is the image column from the left and
t = (tc/|ma| + 1)/2 the row from the top (row 0 of the file).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import AssetError
from .image_io import read_image

#: Face keys in OpenGL order (GL_TEXTURE_CUBE_MAP_POSITIVE_X + i).
FACES = ("px", "nx", "py", "ny", "pz", "nz")
#: Human description of each face, used in messages.
FACE_NAMES = {"px": "+X, right", "nx": "-X, left", "py": "+Y, top", "ny": "-Y, bottom",
              "pz": "+Z, front", "nz": "-Z, back"}
#: File-name stems (or stem tokens) recognised in ``folder``, per face.
FACE_ALIASES = {
    "px": ("px", "posx", "right", "rt"),
    "nx": ("nx", "negx", "left", "lf"),
    "py": ("py", "posy", "top", "up", "roof"),
    "ny": ("ny", "negy", "bottom", "dn", "down", "ground"),
    "pz": ("pz", "posz", "front", "ft"),
    "nz": ("nz", "negz", "back", "bk"),
}
#: File-name stems (or tokens) of one image for the four lateral faces (the course's woods skybox).
SIDES_ALIASES = ("sides", "side")
#: The lateral faces, which ``sides`` fills.
LATERAL = ("px", "nx", "pz", "nz")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr")


def np_direction_to_face(d):
    """World directions (..., 3) -> (face index 0..5, s, t) by the GL table; s, t in [0, 1]."""
    d = np.asarray(d, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    face = np.where(is_x, np.where(x > 0, 0, 1), np.where(is_y, np.where(y > 0, 2, 3), np.where(z > 0, 4, 5)))
    ma = np.where(is_x, ax, np.where(is_y, ay, az))
    sc = np.choose(face, [-z, z, x, x, x, -x])
    tc = np.choose(face, [-y, -y, z, -z, -y, -y])
    ma = np.maximum(ma, 1e-30)
    return face, 0.5 * (sc / ma + 1.0), 0.5 * (tc / ma + 1.0)


def np_face_to_direction(face, a, b):
    """Inverse of the table: face coordinates a = 2s - 1, b = 2t - 1 -> unnormalised direction."""
    face = np.asarray(face)
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    one = np.ones_like(a)
    x = np.choose(face, [one, -one, a, a, a, -a])
    y = np.choose(face, [-b, -b, one, -one, -b, -b])
    z = np.choose(face, [-a, a, b, -b, one, -one])
    return np.stack([x, y, z], axis=-1)


def face_directions(face, a, b):
    """Unit world directions of face coordinates (a, b) of one face (``np_face_to_direction``, normalised)."""
    d = np_face_to_direction(np.full(np.shape(a), face), a, b)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)




def _face_label(key):
    return f"face {key} ({FACE_NAMES[key]})"


def _read_face(value, key, base=None):
    """One face -> (float32 (H, W, 3) linear, label for messages)."""
    import mitsuba as mi  # only to recognise in-memory faces; the variant is set by then

    if isinstance(value, (str, Path)):
        path = Path(value)
        if base is not None and not path.is_absolute():
            path = Path(base) / path
        if not path.exists():
            raise AssetError(path, f"cube-map {_face_label(key)}: no such image file")
        array = read_image(path, "linear" if path.suffix.lower() == ".exr" else "srgb")
        label = str(path)
    elif isinstance(value, mi.Bitmap):
        # Bitmaps flagged sRGB are linearised by the conversion; float bitmaps stay as they are.
        array = np.array(value.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, False))
        label = f"<in-memory {_face_label(key)}>"
    elif isinstance(value, (mi.TensorXf, np.ndarray)):
        array = np.array(value, dtype=np.float32)
        label = f"<in-memory {_face_label(key)}>"
    else:
        raise AssetError(None, f"cube-map {_face_label(key)} must be a file name, mi.Bitmap or mi.TensorXf, "
                               f"got {type(value).__name__}")
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 2, 3, 4):
        raise AssetError(label, f"cube-map {_face_label(key)} must be an (H, W, C) image, got shape {array.shape}")
    array = array[..., :1].repeat(3, axis=2) if array.shape[2] < 3 else array[..., :3]
    if not np.all(np.isfinite(array)):
        raise AssetError(label, f"cube-map {_face_label(key)} holds NaN or infinite values")
    return np.ascontiguousarray(array, dtype=np.float32), label


def find_folder_faces(folder):
    """Map face keys (and ``sides``) to the image files of ``folder`` by their names.

    A file matches a face when its stem, or one of the stem's ``_``/``-``/``.``-separated
    tokens, is one of ``FACE_ALIASES`` (``sides`` for the lateral faces). Variants of one name
    (``sorbin_up`` and ``sorbin_up_no_flip``) are resolved to the shortest stem; two names for
    one face (``top.jpg`` and ``py.jpg``, or ``top.jpg`` and ``top.png``) raise ``AssetError``
    naming both files, since either could be the face the folder's author meant.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise AssetError(folder, "cube-map folder does not exist" if not folder.exists() else "not a folder")
    candidates = {}
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda p: (len(p.stem), p.name))
    for path in files:
        stem = path.stem.lower()
        tokens = set(re.split(r"[_\-. ]+", stem)) | {stem}
        for key, aliases in list(FACE_ALIASES.items()) + [("sides", SIDES_ALIASES)]:
            alias = next((a for a in aliases if a in tokens), None)
            if alias is not None:
                candidates.setdefault(key, []).append((path, alias))
    return {key: _one_file_per_face(folder, key, matches) for key, matches in candidates.items()}


def _one_file_per_face(folder, key, matches):
    """The file for one face among those whose names match it (sorted shortest stem first)."""
    best, best_alias = matches[0]
    label = _face_label(key) if key in FACE_NAMES else "the lateral faces (sides)"
    for path, alias in matches[1:]:
        if alias != best_alias or len(path.stem) == len(best.stem):
            raise AssetError(folder, f"two files name cube-map {label}: {best.name} and {path.name}; "
                                     "keep one of them")
    return best


def _require_all_faces(sources, folder=None) -> None:
    """Raise ``AssetError`` listing the faces ``sources`` lacks (``sides`` fills the lateral ones)."""
    missing = [k for k in FACES if k not in sources and not ("sides" in sources and k in LATERAL)]
    if missing:
        names = "; ".join(f"{_face_label(k)}" + (f" (no file named {', '.join(FACE_ALIASES[k])} with "
                          f"{'/'.join(IMAGE_SUFFIXES)})" if folder is not None else "") for k in missing)
        hint = "" if folder is not None else " (give px, nx, py, ny, pz, nz, or folder, or sides for the lateral faces)"
        raise AssetError(folder, f"cube map is missing {names}{hint}")


def check_folder_faces(folder) -> dict:
    """The face files of a cube-map ``folder`` (``find_folder_faces``), raising ``AssetError`` when one is missing.

    Reads names only, no pixels: scene builders call it to fail before a scene is loaded.
    """
    found = find_folder_faces(folder)
    _require_all_faces(found, Path(folder))
    return found


def load_faces(props_get, has):
    """Gather the six faces from the plugin's properties -> ((6, N, N, 3) float32, labels)."""
    folder = props_get("folder") if has("folder") else None
    sources, labels = {}, {}
    if folder is not None:
        sources.update(find_folder_faces(folder))
    if has("sides"):
        sources["sides"] = props_get("sides")
    for key in FACES:
        if has(key):
            sources[key] = props_get(key)
    if "sides" in sources:
        for key in LATERAL:
            sources.setdefault(key, sources["sides"])
    _require_all_faces(sources, folder)
    stack, first = None, None
    cache = {}
    for index, key in enumerate(FACES):
        value = sources[key]
        ident = id(value) if not isinstance(value, (str, Path)) else str(value)
        if ident not in cache:
            cache[ident] = _read_face(value, key)
        array, label = cache[ident]
        h, w = array.shape[:2]
        if h != w:
            raise AssetError(label, f"cube-map {_face_label(key)} is {w}x{h} pixels; faces must be square")
        if first is None:
            first = (key, w, label)
        elif w != first[1]:
            raise AssetError(label, f"cube-map {_face_label(key)} is {w}x{w} pixels but {first[0]} "
                                    f"({first[2]}) is {first[1]}x{first[1]}; all six faces must have one size")
        if stack is None:  # filled face by face: never the six faces twice in memory
            stack = np.empty((len(FACES), w, w, 3), np.float32)
        stack[index] = array
        labels[key] = label
        if not any(sources[k] is value or (isinstance(value, (str, Path)) and str(sources[k]) == str(value))
                   for k in FACES[index + 1:]):
            cache.pop(ident, None)  # no later face reuses it
    return stack, labels
