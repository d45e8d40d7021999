"""A fit's answer carried back into glTF: the source model rewritten as one self-contained ``.glb``.

At the end of a fit of a glTF model (``fitting``'s ``FitResult.params``, each with its scene ``key``)::

    scenes.export_fitted_gltf(config.resolve_path(config.scene.gltf), out_dir / "fitted.glb",
                              {p.key: p.answer() for p in result.params}, config.scene.options)

``export_fitted_gltf(source, out, fitted, options)`` takes the model a fit loaded
(``scenes.load_gltf(source, **options)``), the fitted values keyed by the scene
parameter keys of that scene (``mi.traverse`` names them, e.g.
``"shape_WaterBottle_n0_p0.bsdf.bsdf.roughness.data"``) and writes ``out``: the
same glTF document with each fitted value put where glTF 2.0 expects it.

What is written
  - a map (a numpy array (H, W) or (H, W, C) of physical values in [0, 1]) becomes
    texels: roughness in G and metallic in B of ``metallicRoughnessTexture``
    (occlusion stays in R where the file packs it into the same image), base
    colour as 8-bit sRGB in ``baseColorTexture`` (its alpha kept), normals (the
    0.5 m + 0.5 encoding) in ``normalTexture``, occlusion in R of
    ``occlusionTexture``; every 8-bit PNG, linear except base colour;
  - its factor becomes 1 (``roughnessFactor``, ``metallicFactor``, the RGB of
    ``baseColorFactor``; a normal map's ``scale`` is dropped): the loader bakes
    factor x texture into the scene's texels, so the fitted texels are the product
    and the texture must be used as is;
  - a constant (a float or an RGB list, or a 1-D array for a ``.data`` key) becomes
    the factor, and its texture goes where no other parameter still reads it; where
    one does (metallic fitted as a constant, roughness left as a map), the constant's
    channel is set to 1 so that the factor alone holds the value.

Resolution. A rewritten image is written at the fitted resolution when every
channel that the material reads from it was fitted. When it must also carry a
channel that was not fitted (WaterBottle's occlusion in R, or metallic when only
roughness was fitted), it keeps the original image's resolution and the fitted
maps are upsampled bilinearly: the carried channel's codes stay exactly as they
were (downsampling them would throw away the file's own detail), and the bilinear
upsample of a map is what the renderer's bilinear lookup of the coarse map
shows, up to the last half coarse texel at the borders of a repeating texture.

Sharing. A texture (or image) used by several materials, or by this material in
another slot whose channels clash, is never changed under its other users: the
fitted material gets its own copy (a new image, and a new texture with the same
sampler), and the others keep the original. An image and texture used only by
the slots being rewritten are replaced in place, so no orphan is left. Materials
are not split: the fitted values of a material shared by several primitives are
one BSDF in the scene, so every primitive gets them. A texture's alternative
sources (``EXT_texture_webp`` and the like) are dropped from a rewritten texture,
since they would still show the old content.

Everything else is kept: meshes, nodes, accessors, samplers, cameras, other
materials, extensions, ``extras``. The binary data is gathered into the one GLB
buffer, buffer view by buffer view, their bytes unchanged (each keeps its
alignment modulo 4); images held as files or data URIs are embedded as buffer
views with their bytes unchanged.

Limits: emission, the alpha mask and glTF's default material (a primitive with
no material) are not written; 16-bit source images are carried as 8-bit; buffer
views with extensions (mesh compression) are refused.
"""
from __future__ import annotations

import copy
import io
import json
import os
import struct
from pathlib import Path

import numpy as np

from .errors import AssetError
from .gltf import PARAMETER_SLOTS, gltf_provenance
from .gltf_io import CHUNK_BIN, CHUNK_JSON, GLB_MAGIC, Document, read_container
from .images import linear_to_srgb

__all__ = ["export_fitted_gltf", "QUANTISATION_BOUND"]

#: The worst difference between a fitted value and the one the written 8-bit texel gives back, per colour space:
#: half a code; for sRGB, times the largest slope of the sRGB decoding curve (2.4 / 1.055 at 1).
QUANTISATION_BOUND = {"linear": 0.5 / 255, "srgb": 0.5 / 255 * 2.4 / 1.055}

#: Values this far outside [0, 1] are float noise of the fitter's mapping and are clipped; beyond it, an error.
_RANGE_SLACK = 1e-4


def export_fitted_gltf(source, out, fitted: dict, options: dict | None = None) -> Path:
    """Write ``out`` (a ``.glb``): the model ``source`` with the ``fitted`` scene-parameter values in its materials.

    ``options`` are the ``scenes.load_gltf`` options the fit's scene was loaded with (they decide which
    shapes exist and how they are named). Raises ``AssetError`` naming the file or the key for every
    problem, before anything is written; ``out`` appears whole or not at all.
    """
    source, out = Path(source), Path(out)
    if out.suffix.lower() != ".glb":
        raise AssetError(out, "the fitted model is written as a binary glTF: the name must end in .glb")
    provenance = gltf_provenance(source, **(options or {}))
    doc_json, glb = read_container(source)
    document = Document(source, doc_json, glb)
    writer = _Writer(document)
    for material, entries in _by_material(provenance, fitted).items():
        writer.write_material(material, entries)
    data = writer.glb_bytes()
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    try:
        partial.write_bytes(data)
        os.replace(partial, out)  # atomic: a reader never sees half a file
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise AssetError(out, f"cannot be written ({exc.strerror or exc})") from None
    return out


# ----------------------------------------------------------------------------- fitted values
class _Entry:
    """One fitted value, checked: a map (H, W, C) or a constant (C,), with its glTF slot."""

    def __init__(self, source, value):
        self.source, self.name, self.slot = source, source.name, source.slot
        self.value = value
        self.is_map = value.ndim == 3


def _checked_value(key: str, value, channels: int) -> np.ndarray:
    """A fitted value as float64, finite, in [0, 1] (float noise clipped), with the slot's channel count."""
    array = np.asarray(value, dtype=np.float64)
    if array.size == 0:
        raise AssetError(key, "the fitted value is empty")
    if not np.all(np.isfinite(array)):
        raise AssetError(key, f"the fitted value has {int(np.sum(~np.isfinite(array)))} NaN or infinite entries")
    low, high = float(array.min()), float(array.max())
    if low < -_RANGE_SLACK or high > 1 + _RANGE_SLACK:
        raise AssetError(key, f"fitted values must lie in [0, 1] to be written as glTF texels, got [{low:.4g}, {high:.4g}]")
    array = np.clip(array, 0.0, 1.0)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim == 3:
        if array.shape[2] != channels:
            raise AssetError(key, f"a map of {channels} channel(s) is expected, got shape {array.shape}")
        if min(array.shape[:2]) < 1:
            raise AssetError(key, f"the map has shape {array.shape}")
        return array
    if array.ndim > 3:
        raise AssetError(key, f"a map must be (H, W) or (H, W, C), got shape {array.shape}")
    flat = array.ravel()
    if flat.size == 1:
        return np.repeat(flat, channels)
    if flat.size != channels:
        raise AssetError(key, f"a constant of {channels} value(s) is expected, got {flat.size}")
    return flat


def _by_material(provenance, fitted: dict) -> dict:
    """{glTF material index: {parameter name: _Entry}}, every key checked and read through the provenance."""
    grouped: dict[int, dict[str, _Entry]] = {}
    for key, value in fitted.items():
        try:
            source = provenance.parameter(key)
        except KeyError as exc:
            raise AssetError(None, exc.args[0]) from None
        entry = _Entry(source, _checked_value(key, value, len(source.slot.channels)))
        if entry.is_map and source.texture is None:
            raise AssetError(key, f"material {source.material} has no {source.slot.texture} to put the map in")
        if not entry.is_map and source.slot.factor is None:
            raise AssetError(key, f"glTF has no factor for {entry.name}: fit it as a map to write it")
        material = grouped.setdefault(source.material, {})
        if entry.name in material:
            raise AssetError(key, f"material {source.material}'s {entry.name} is given twice "
                                  f"(also as {material[entry.name].source.key})")
        material[entry.name] = entry
    return grouped


# ----------------------------------------------------------------------------- images
def _decode_codes(data: bytes, name: str) -> np.ndarray:
    """An encoded image as 8-bit codes (H, W, C), C in {1, 2, 3, 4}; 16-bit images rounded to 8 bits."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            if im.mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            if im.mode in ("L", "LA", "RGB", "RGBA"):
                codes = np.asarray(im, dtype=np.uint8)
            else:  # 16-bit grey and the like: scale to 8 bits
                wide = np.asarray(im, dtype=np.float64)
                top = 65535.0 if wide.max() > 255 else 255.0
                codes = np.round(wide / top * 255.0).astype(np.uint8)
    except Exception as exc:  # PIL raises many types for truncated or foreign data
        raise AssetError(name, f"cannot be decoded ({exc.__class__.__name__}: {exc})") from None
    return codes if codes.ndim == 3 else codes[..., None]


def _resample(values: np.ndarray, shape) -> np.ndarray:
    """Resample float (H, W, C) to ``shape`` = (h, w) with PIL's bilinear filter (area-weighted when shrinking)."""
    from PIL import Image

    h, w = int(shape[0]), int(shape[1])
    if values.shape[:2] == (h, w):
        return values
    planes = [np.asarray(Image.fromarray(np.ascontiguousarray(values[..., c], np.float32), mode="F")
                         .resize((w, h), Image.BILINEAR)) for c in range(values.shape[2])]
    return np.stack(planes, axis=-1).astype(np.float64)


def _encode_png(codes: np.ndarray) -> bytes:
    from PIL import Image

    mode = {1: "L", 2: "LA", 3: "RGB", 4: "RGBA"}[codes.shape[2]]
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(codes if codes.shape[2] > 1 else codes[..., 0]), mode=mode) \
        .save(buffer, format="PNG")
    return buffer.getvalue()


def _mime_type(data: bytes, uri: str | None) -> str:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if uri and uri.startswith("data:"):
        return uri[5:].split(";")[0].split(",")[0] or "application/octet-stream"
    suffix = Path(uri or "").suffix.lower()
    return {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp",
            ".ktx2": "image/ktx2"}.get(suffix, "application/octet-stream")


# ----------------------------------------------------------------------------- the rewrite
def _texture_refs(node, found=None, parent_key=""):
    """Every textureInfo in a JSON tree: (the dict, its key). glTF and its extensions name them ``...Texture``."""
    found = [] if found is None else found
    if isinstance(node, dict):
        if parent_key.endswith("Texture") and isinstance(node.get("index"), int):
            found.append(node)
        for key, value in node.items():
            _texture_refs(value, found, key)
    elif isinstance(node, list):
        for value in node:
            _texture_refs(value, found, parent_key)
    return found


def _image_sources(texture: dict) -> list[int]:
    """The image indices a texture refers to: ``source`` and any extension's alternative ``source``."""
    sources = [texture["source"]] if isinstance(texture.get("source"), int) else []
    for ext in (texture.get("extensions") or {}).values():
        if isinstance(ext, dict) and isinstance(ext.get("source"), int):
            sources.append(ext["source"])
    return sources


class _Writer:
    """The document being rewritten: the JSON (a copy), each buffer view's bytes, the images' new content."""

    def __init__(self, document: Document):
        self.document = document
        self.json = copy.deepcopy(document.json)
        for i, view in enumerate(self.json.get("bufferViews", [])):
            if view.get("extensions"):
                raise AssetError(document.path, f"bufferView {i} has extensions "
                                                f"({', '.join(view['extensions'])}); such files are not rewritten")
        self.views = [bytes(document.buffer_view(i, f"bufferView {i}")[0])
                      for i in range(len(self.json.get("bufferViews", [])))]
        self._codes: dict[int, np.ndarray] = {}
        self._embed_images()

    # -- the container ----------------------------------------------------------------------
    def _embed_images(self):
        """Images held as files or data URIs become buffer views (their bytes unchanged): a GLB stands alone."""
        for i, image in enumerate(self.json.get("images", [])):
            if "uri" in image:
                data, _ = self.document.image_bytes(i, f"image {i}")
                uri = image.pop("uri")
                image["bufferView"] = self._add_view(data)
                image["mimeType"] = image.get("mimeType") or _mime_type(data, uri)

    def _add_view(self, data: bytes) -> int:
        self.views.append(bytes(data))
        self.json.setdefault("bufferViews", []).append({"buffer": 0, "byteLength": len(data)})
        return len(self.views) - 1

    def glb_bytes(self) -> bytes:
        """The GLB: the JSON chunk, then one BIN chunk holding every buffer view in order."""
        doc = self.json
        original = self.document.json.get("bufferViews", [])
        blob = bytearray()
        for i, (view, data) in enumerate(zip(doc.get("bufferViews", []), self.views)):
            # Keep each view's offset modulo 4 as it was, so that every accessor stays aligned to its components.
            want = original[i].get("byteOffset", 0) % 4 if i < len(original) else 0
            while len(blob) % 4 != want:
                blob.append(0)
            view["buffer"], view["byteOffset"], view["byteLength"] = 0, len(blob), len(data)
            blob.extend(data)
        while len(blob) % 4:
            blob.append(0)
        if blob:
            first = dict(doc.get("buffers", [{}])[0]) if doc.get("buffers") else {}
            first.pop("uri", None)
            first["byteLength"] = len(blob)
            doc["buffers"] = [first]
        else:
            doc.pop("buffers", None)
        text = json.dumps(doc, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
        text += b" " * (-len(text) % 4)
        body = struct.pack("<II", len(text), CHUNK_JSON) + text
        if blob:
            body += struct.pack("<II", len(blob), CHUNK_BIN) + bytes(blob)
        return struct.pack("<III", GLB_MAGIC, 2, 12 + len(body)) + body

    # -- images -----------------------------------------------------------------------------
    def codes(self, image_index: int) -> np.ndarray:
        """The source image's 8-bit codes, from the file as it was (not from anything rewritten)."""
        if image_index not in self._codes:
            data, name = self.document.image_bytes(image_index, f"image {image_index}")
            self._codes[image_index] = _decode_codes(data, f"{self.document.path}: {name}")
        return self._codes[image_index]

    def _image_owned(self, image_index: int, texture_index: int) -> bool:
        """Whether only ``texture_index`` shows this image, and its buffer view holds nothing else."""
        for t, texture in enumerate(self.json.get("textures", [])):
            if t != texture_index and image_index in _image_sources(texture):
                return False
        return True

    def _put_image(self, image_index: int | None, png: bytes) -> int:
        """Replace image ``image_index``'s content (None: add an image); returns the image index."""
        images = self.json.setdefault("images", [])
        if image_index is None:
            images.append({"bufferView": self._add_view(png), "mimeType": "image/png"})
            return len(images) - 1
        image = images[image_index]
        view = image.get("bufferView")
        shared = view is None or any(a.get("bufferView") == view for a in self.json.get("accessors", [])) or \
            any(j != image_index and other.get("bufferView") == view for j, other in enumerate(images))
        image["bufferView"] = self._add_view(png) if shared else view
        if not shared:
            self.views[view] = png
        image["mimeType"] = "image/png"
        return image_index

    # -- materials --------------------------------------------------------------------------
    def write_material(self, material_index: int, entries: dict):
        material = self.json["materials"][material_index]
        self._set_constants(material, entries)
        slots = self._slots(material)
        # Which textureInfos change, and what each channel of each becomes.
        plans = {}
        for texture_key, info in slots.items():
            names = [n for n, s in PARAMETER_SLOTS.items() if s.texture == texture_key]
            fitted_here = [entries[n] for n in names if n in entries]
            if not fitted_here:
                continue
            if all(not e.is_map for e in fitted_here) and len(fitted_here) == len(names) \
                    and not self._needs_alpha(material, texture_key):
                _slot_of(texture_key).holder(material).pop(texture_key)  # the factors hold every value now
                continue
            plans[texture_key] = fitted_here
        for group in self._groups(material, plans):
            self._rewrite_group(material, group, plans)

    def _slots(self, material) -> dict:
        """{textureInfo key: textureInfo} of the slots pbrfit writes, as the material has them now."""
        found = {}
        for slot in PARAMETER_SLOTS.values():
            info = slot.holder(material).get(slot.texture)
            if isinstance(info, dict):
                found[slot.texture] = info
        return found

    @staticmethod
    def _needs_alpha(material, texture_key) -> bool:
        return texture_key == "baseColorTexture" and material.get("alphaMode", "OPAQUE") != "OPAQUE"

    @staticmethod
    def _set_constants(material, entries):
        """Constants become factors; maps set their factor to 1 (the loader baked the factor into the texels)."""
        pbr = material.setdefault("pbrMetallicRoughness", {})
        for name, entry in entries.items():
            if name == "base_color":
                alpha = pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])[3]
                rgb = [1.0, 1.0, 1.0] if entry.is_map else [float(v) for v in entry.value]
                pbr["baseColorFactor"] = rgb + [alpha]
            elif name in ("roughness", "metallic"):
                pbr[entry.slot.factor] = 1.0 if entry.is_map else float(entry.value[0])
            elif name == "normals":
                material["normalTexture"].pop("scale", None)
        if not pbr:
            material.pop("pbrMetallicRoughness")

    def _groups(self, material, plans) -> list[list[str]]:
        """textureInfo keys that share one texture and can share one new image (their channels do not clash)."""
        slots = self._slots(material)
        by_texture: dict[int, list[str]] = {}
        for key, info in slots.items():
            by_texture.setdefault(info["index"], []).append(key)
        groups = []
        for keys in by_texture.values():
            if not any(k in plans for k in keys):
                continue
            channels = [c for k in keys for c in self._read_channels(material, k)]
            if len(channels) == len(set(channels)):
                groups.append(keys)
            else:  # one image cannot hold both: each rewritten slot gets its own copy
                groups.extend([k] for k in keys if k in plans)
        return groups

    def _read_channels(self, material, texture_key) -> list[int]:
        """The image channels a textureInfo's parameters read (base colour's alpha too where the mode uses it)."""
        channels = sorted({c for s in PARAMETER_SLOTS.values() if s.texture == texture_key for c in s.channels})
        return channels + ([3] if self._needs_alpha(material, texture_key) else [])

    def _rewrite_group(self, material, keys, plans):
        slots = self._slots(material)
        texture_index = slots[keys[0]]["index"]
        texture = self.json["textures"][texture_index]
        image_index = texture.get("source")
        if not isinstance(image_index, int):
            raise AssetError(self.document.path, f"texture {texture_index} has no source image to rewrite")
        original = self.codes(image_index)
        # Output channels: RGB, plus alpha where the source has one (base colour's alpha is kept).
        out_channels = 4 if original.shape[2] in (2, 4) else 3
        carried = _expand(original, out_channels).astype(np.float64) / 255.0
        written: dict[int, np.ndarray] = {}  # channel -> values in [0, 1] (map or a filled constant)
        colorspace: dict[int, str] = {}
        for key in keys:
            for entry in plans.get(key, []):
                for c, channel in enumerate(entry.slot.channels):
                    written[channel] = entry.value[..., c] if entry.is_map else None  # None: filled with 1
                    colorspace[channel] = entry.slot.colorspace
        shape = self._resolution(material, keys, written, original)
        codes = np.round(_resample(carried, shape) * 255.0)
        for channel, values in written.items():
            plane = np.ones(shape) if values is None else _resample(values[..., None], shape)[..., 0]
            if colorspace[channel] == "srgb":
                plane = linear_to_srgb(plane)
            codes[..., channel] = np.round(np.clip(plane, 0.0, 1.0) * 255.0)
        png = _encode_png(codes.astype(np.uint8))
        # In place where only these slots use the texture (and only it the image); a copy otherwise.
        owned_texture = sum(ref["index"] == texture_index for ref in _texture_refs(self.json)) == len(keys)
        if owned_texture:
            in_place = self._image_owned(image_index, texture_index) and \
                all(s == image_index for s in _image_sources(texture))
            texture["source"] = self._put_image(image_index if in_place else None, png)
            _drop_alternative_sources(texture)
        else:
            new_texture = {k: copy.deepcopy(v) for k, v in texture.items() if k != "name"}
            new_texture["source"] = self._put_image(None, png)
            _drop_alternative_sources(new_texture)
            self.json["textures"].append(new_texture)
            for key in keys:
                slots[key]["index"] = len(self.json["textures"]) - 1

    def _resolution(self, material, keys, written, original) -> tuple[int, int]:
        """The fitted maps' largest shape, or the original's where a channel read from it was not fitted."""
        read = {c for k in keys for c in self._read_channels(material, k)}
        if read - set(written):
            return original.shape[:2]
        shapes = [v.shape[:2] for v in written.values() if v is not None]
        return max(shapes, key=lambda s: s[0] * s[1]) if shapes else original.shape[:2]


def _slot_of(texture_key: str):
    return next(s for s in PARAMETER_SLOTS.values() if s.texture == texture_key)


def _expand(codes: np.ndarray, channels: int) -> np.ndarray:
    """8-bit codes to ``channels`` (3 or 4): grey stands for R, G and B alike (as the loader reads it)."""
    colour = codes[..., :1].repeat(3, axis=2) if codes.shape[2] in (1, 2) else codes[..., :3]
    if channels == 4:
        alpha = codes[..., -1:] if codes.shape[2] in (2, 4) else np.full(codes.shape[:2] + (1,), 255, np.uint8)
        return np.concatenate([colour, alpha], axis=2)
    return colour


def _drop_alternative_sources(texture: dict):
    extensions = texture.get("extensions")
    if not isinstance(extensions, dict):
        return
    for name in [n for n, e in extensions.items() if isinstance(e, dict) and "source" in e]:
        extensions.pop(name)
    if not extensions:
        texture.pop("extensions")
