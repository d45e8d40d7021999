"""Small synthetic glTF files for the loader's tests: a valid quad to start from, then break it.

``quad()`` returns ``(doc, blob)``: a JSON dict and its binary buffer for a 1 x 1
quad in the XY plane facing +Z (4 vertices, 2 triangles, uint16 indices,
POSITION/NORMAL/TEXCOORD_0), one node, one scene, a default material. Tests
mutate the dict (or the bytes) and write it with ``write_gltf``/``write_glb``.
"""
from __future__ import annotations

import base64
import copy
import io
import json
import struct

import numpy as np

QUAD_POSITIONS = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], np.float32)
QUAD_NORMALS = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
QUAD_UVS = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)  # v = 0 at the top (+Y), as glTF
QUAD_INDICES = np.array([0, 1, 2, 0, 2, 3], np.uint16)


class Blob:
    """A binary buffer under construction; ``add`` appends 4-byte-aligned data and returns a bufferView."""

    def __init__(self, doc):
        self.doc, self.data = doc, bytearray()

    def add(self, array, target=None, stride=None) -> int:
        raw = np.ascontiguousarray(array).tobytes()
        while len(self.data) % 4:
            self.data.append(0)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target:
            view["target"] = target
        if stride:
            view["byteStride"] = stride
        self.data.extend(raw)
        self.doc.setdefault("bufferViews", []).append(view)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, array, type_, component=5126, **extra) -> int:
        array = np.asarray(array)
        view = self.add(array)
        acc = {"bufferView": view, "componentType": component, "count": int(array.shape[0]), "type": type_, **extra}
        self.doc.setdefault("accessors", []).append(acc)
        return len(self.doc["accessors"]) - 1

    def finish(self) -> bytes:
        while len(self.data) % 4:
            self.data.append(0)
        self.doc["buffers"] = [{"byteLength": len(self.data), "uri": "quad.bin"}]
        return bytes(self.data)


def quad(positions=QUAD_POSITIONS, normals=QUAD_NORMALS, uvs=QUAD_UVS, indices=QUAD_INDICES, mode=None):
    """(doc, blob) of the quad; pass None to leave an attribute (or the indices) out."""
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}]}
    blob = Blob(doc)
    attributes = {"POSITION": blob.accessor(positions, "VEC3", min=np.min(positions, 0).tolist(),
                                            max=np.max(positions, 0).tolist())}
    if normals is not None:
        attributes["NORMAL"] = blob.accessor(normals, "VEC3")
    if uvs is not None:
        attributes["TEXCOORD_0"] = blob.accessor(uvs, "VEC2")
    prim = {"attributes": attributes}
    if indices is not None:
        component = {np.uint8: 5121, np.uint16: 5123, np.uint32: 5125}[np.asarray(indices).dtype.type]
        prim["indices"] = blob.accessor(np.asarray(indices).reshape(-1, 1), "SCALAR", component)
    if mode is not None:
        prim["mode"] = mode
    doc["meshes"] = [{"name": "quad", "primitives": [prim]}]
    return doc, blob.finish()


def add_attribute(doc, blob, name, values, kind):
    """Append float32 ``values`` to the blob as a new view and accessor, used as the quad's attribute ``name``."""
    values = np.ascontiguousarray(values, np.float32)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": values.nbytes})
    doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126,
                             "count": len(values), "type": kind})
    blob = blob + values.tobytes()
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["meshes"][0]["primitives"][0]["attributes"][name] = len(doc["accessors"]) - 1
    return doc, blob


def png_bytes(rgb_u8) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.asarray(rgb_u8, np.uint8)).save(out, format="PNG")
    return out.getvalue()


def with_texture(doc, image_uri="tex.png", slot="baseColorTexture", **info):
    """Give the quad a material with one texture (image ``image_uri``)."""
    doc = copy.deepcopy(doc)
    doc["images"] = [{"uri": image_uri}]
    doc["textures"] = [{"source": 0}]
    material = {"pbrMetallicRoughness": {"metallicFactor": 0.0}}
    if slot in ("baseColorTexture", "metallicRoughnessTexture"):
        material["pbrMetallicRoughness"][slot] = {"index": 0, **info}
    else:
        material[slot] = {"index": 0, **info}
    doc["materials"] = [material]
    doc["meshes"][0]["primitives"][0]["material"] = 0
    return doc


def write_gltf(folder, doc, blob, name="quad.gltf", embed=False, files=None):
    """Write ``name`` (+ quad.bin unless embedded as a data URI, + extra ``files`` {name: bytes})."""
    doc = copy.deepcopy(doc)
    if embed:
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    elif blob is not None:
        (folder / doc["buffers"][0]["uri"]).write_bytes(blob)
    for file_name, data in (files or {}).items():
        (folder / file_name).write_bytes(data)
    path = folder / name
    path.write_text(json.dumps(doc))
    return path


def glb_bytes(doc, blob, version=2, magic=b"glTF", length_delta=0) -> bytes:
    doc = copy.deepcopy(doc)
    doc["buffers"] = [{"byteLength": len(blob)}]
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    return magic + struct.pack("<II", version, 12 + len(body) + length_delta) + body


def write_glb(folder, doc, blob, name="quad.glb", **kw):
    path = folder / name
    path.write_bytes(glb_bytes(doc, blob, **kw))
    return path
