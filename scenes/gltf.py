"""glTF 2.0 (.gltf + .bin + images, .gltf with data URIs, .glb) -> a Mitsuba scene dict.

``load_gltf(path, **options)`` reads and checks the whole file first, then
builds one in-memory ``mi.Mesh`` per mesh primitive instance (world-space
vertices baked in), its ``gltf_pbr`` material (wrapped in ``normal_map`` and
``mask`` where needed), an ``area`` emitter for emissive materials, the camera
and the KHR_lights_punctual lights. ``mi.load_dict`` takes the result as it is;
its ``shape_*``/``light_*`` entries can be merged into another scene dict.
``gltf_provenance(path, **options)`` says which node, mesh, primitive and material
made each shape and each material parameter key (``scenes.gltf_export`` writes a
fit's values back into the file with it).

Options (all keyword):

==================  =========================================================================
``scene``           index of the glTF scene to load (default: ``scene``, else 0, else every
                    root node when the file has no scenes)
``camera``          index of the glTF *camera* to use (default: the first camera node met);
                    ``auto_camera`` frames the bounding box instead
``auto_camera``     frame the bounding box (default True when the file has no camera)
``view``            direction from the target to the auto camera, default (0, 0.25, 1)
``fov``             auto camera field of view in degrees (smaller axis), default 40
``normalize``       centre the model and scale it into a unit box (largest side 1); cameras
                    and lights move with it (light intensities are not rescaled)
``resolution``      int (longer side) or (width, height); default 256
``spp``             samples per pixel (default 64)
``integrator``      a Mitsuba integrator dict or type name (default ``path``, ``max_depth``)
``max_depth``       for the default integrator (default 8: masks and glass need depth)
``environment``     ``"auto"`` (default: a constant white sky when the file has no light),
                    ``None``/``False`` (none: emissive surfaces only), a float or RGB
                    (``constant``), an image path (``envmap``) or an emitter dict
``light_scale``     glTF candela/lux -> Mitsuba W/sr, W/m^2 (default 1, as glTF viewers
                    treat them; 1/683 for a radiometric reading of photometric units)
``repair_normals``  zero-length NORMALs: False (default) refuses the file, True replaces
                    them by area-weighted face normals with a warning
``bsdf``            ``"gltf_pbr"`` (default) or ``"principled"`` (Mitsuba's own, for
                    comparisons; occlusion is dropped, normal maps use ``normal_map`` still),
                    or a BSDF dict that replaces every material (e.g. a mirror)
``to_world``        a transform (``mi.ScalarTransform4f`` or 4x4 array) applied after
                    ``normalize``, to place the model in a larger scene
==================  =========================================================================

Conventions. glTF and Mitsuba are both right-handed, +Y up, metres: nothing is
flipped. glTF's UV origin is the image's top-left, as in Mitsuba's ``bitmap``:
UVs go in unchanged. A glTF camera looks down its -Z, a Mitsuba camera down +Z:
the camera's world matrix is post-multiplied by a half turn about Y (x and z
negated; a rotation, so handedness is kept); spot lights likewise.

Limits (documented in docs/gltf.md). Mitsuba meshes carry one UV set: a
material whose textures use TEXCOORD_0 and TEXCOORD_1 gets the base colour's set
(warning). Mitsuba's bitmap has one wrap mode for both axes: when wrapS and
wrapT differ, the mode of the axis whose UVs leave [0, 1] is used (warning if
both do). Minification filters are ignored (no mip-maps). Skins, morph targets
and vertex colours are ignored (warning). Points and lines are skipped
(warning). doubleSided=false keeps the back faces black (a path tracer has no
back-face culling). alphaMode MASK: a ``mask`` BSDF whose opacity is alpha
thresholded at alphaCutoff; BLEND: ``mask`` with opacity = alpha (stochastic,
order-independent transparency: alpha read as coverage).
"""
from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np

import materials  # noqa: F401  (bootstrap before Mitsuba)
import mitsuba as mi

from .errors import AssetError
from .gltf_io import Document, read_container
from .images import bitmap_texture, image_from_bytes, srgb_to_linear
from .mikktspace import generate_tangents

__all__ = ["load_gltf", "read_gltf", "gltf_provenance", "GltfProvenance", "ShapeSource", "ParameterSource",
           "PARAMETER_SLOTS"]

_FLOAT = [(5126, False)]
_UV_TYPES = [(5126, False), (5121, True), (5123, True)]
_INDEX_TYPES = [(5121, False), (5123, False), (5125, False)]
_MODES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP", 4: "TRIANGLES", 5: "TRIANGLE_STRIP",
          6: "TRIANGLE_FAN"}
_WRAP = {10497: "repeat", 33071: "clamp", 33648: "mirror"}
_FILTER = {9728: "nearest", 9729: "bilinear"}
_SRGB_LUT = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)  # 8-bit sRGB -> linear, exact per code


# ================================================================================= geometry
def _mat_trs(doc, node, where):
    """Local 4x4 matrix of a node: ``matrix`` (column-major) or T * R * S."""
    if "matrix" in node:
        m = np.array(doc.field(node, "matrix", ("numbers", 16), where), np.float64).reshape(4, 4).T
        if any(k in node for k in ("translation", "rotation", "scale")):
            doc.warn(f"{where} has both 'matrix' and TRS properties (not allowed); using 'matrix'")
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise doc.error(f"{where}.matrix is not affine (last row {m[3].tolist()}, expected [0, 0, 0, 1])")
        return m
    t = doc.field(node, "translation", ("numbers", 3), where, default=[0.0, 0.0, 0.0])
    q = np.array(doc.field(node, "rotation", ("numbers", 4), where, default=[0.0, 0.0, 0.0, 1.0]))
    s = doc.field(node, "scale", ("numbers", 3), where, default=[1.0, 1.0, 1.0])
    norm = np.linalg.norm(q)
    if norm < 1e-8:
        raise doc.error(f"{where}.rotation {q.tolist()} is a zero quaternion (no rotation can be read from it)")
    if abs(norm - 1.0) > 1e-3:
        doc.warn(f"{where}.rotation {q.tolist()} is not a unit quaternion (length {norm:.4g}); normalised")
    x, y, z, w = q / norm
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(s)[None, :]
    m[:3, 3] = t
    return m


def _walk_nodes(doc, scene_option):
    """[(node index, world matrix)] for every node under the chosen scene's roots, checked as a forest."""
    nodes = doc.array("nodes")
    scenes = doc.array("scenes")
    parent = {}
    children_of = {}
    for i, node in enumerate(nodes):
        kids = doc.field(node, "children", "array", f"node {i}", default=[])
        for k in kids:
            doc.item("nodes", k, f"node {i}.children")
            if k == i:
                raise doc.error(f"node {i} lists itself as a child (the node graph must be a tree)")
            if k in parent:
                raise doc.error(f"node {k} is a child of both node {parent[k]} and node {i} "
                                "(the node hierarchy must be a forest)")
            parent[k] = i
        children_of[i] = kids
    # A cycle shows up as a parent chain that comes back to a node of the chain (each node has <= 1 parent).
    state = [0] * len(nodes)  # 0 unseen, 1 on the chain being walked, 2 known to reach a root
    for i in range(len(nodes)):
        chain, j = [], i
        while j is not None and state[j] == 0:
            state[j] = 1
            chain.append(j)
            j = parent.get(j)
        if j is not None and state[j] == 1:
            loop = chain[chain.index(j):]
            text = " -> ".join(str(n) for n in reversed(loop + [j]))
            raise doc.error(f"the node graph has a cycle ({text}): a node cannot be its own ancestor")
        for n in chain:
            state[n] = 2
    if scene_option is not None:
        roots_where = f"scene {scene_option}"
        scene = doc.item("scenes", scene_option, "the 'scene' option")
    elif "scene" in doc.json:
        index = doc.field(doc.json, "scene", "int", "the glTF document")
        if not scenes:
            raise doc.error(f"'scene' is {index} but the file defines no scenes: nothing to render")
        scene = doc.item("scenes", index, "the document's 'scene'")
        roots_where = f"scene {index}"
    elif scenes:
        scene, roots_where = scenes[0], "scene 0"
    else:
        scene, roots_where = {"nodes": [i for i in range(len(nodes)) if i not in parent]}, "the root nodes"
    roots = doc.field(scene, "nodes", "array", roots_where, default=[])
    if not roots:
        raise doc.error(f"{roots_where} has no nodes: nothing to render")
    order = []
    for r in roots:
        doc.item("nodes", r, f"{roots_where}.nodes")
        if r in parent:
            raise doc.error(f"{roots_where} lists node {r}, which is a child of node {parent[r]} "
                            "(a scene lists root nodes only)")
        stack = [(r, np.eye(4))]
        while stack:  # iterative, so deep hierarchies cannot overflow Python's stack
            i, parent_world = stack.pop()
            world = parent_world @ _mat_trs(doc, nodes[i], f"node {i}")
            order.append((i, world))
            stack.extend((k, world) for k in reversed(children_of[i]))
    return order


def _triangles(doc, mode, indices, count, where):
    """(F, 3) triangle list from TRIANGLES / TRIANGLE_STRIP / TRIANGLE_FAN indices."""
    idx = indices if indices is not None else np.arange(count, dtype=np.int64)
    n = len(idx)
    if mode == 4:
        if n % 3:
            what = "indices" if indices is not None else "vertices"
            raise doc.error(f"{where}: {n} {what} do not make whole triangles (mode TRIANGLES needs a "
                            "multiple of 3)")
        return idx.reshape(-1, 3)
    if n < 3:
        raise doc.error(f"{where}: a {_MODES[mode]} needs at least 3 vertices, got {n}")
    k = np.arange(n - 2)
    if mode == 5:  # strips alternate winding so that every triangle faces the same way
        even = (k % 2) == 0
        a = np.where(even, idx[k], idx[k + 1])
        b = np.where(even, idx[k + 1], idx[k])
        return np.stack([a, b, idx[k + 2]], axis=1)
    return np.stack([np.full(n - 2, idx[0]), idx[k + 1], idx[k + 2]], axis=1)  # fan


def _read_primitive(doc, mesh_index, prim_index, prim, uv_set, repair_normals):
    """Geometry of one primitive in its node's local space, or None when it has nothing to render."""
    mesh = doc.array("meshes")[mesh_index]
    mesh_name = mesh.get("name") if isinstance(mesh.get("name"), str) else None
    where = f"mesh {mesh_index}{f' ({mesh_name!r})' if mesh_name else ''} primitive {prim_index}"
    mode = doc.field(prim, "mode", "int", where, default=4)
    if mode not in _MODES:
        raise doc.error(f"{where} has mode {mode}, which is not a glTF primitive mode (0..6)")
    attributes = doc.field(prim, "attributes", "object", where, required=True)
    if "POSITION" not in attributes:
        raise doc.error(f"{where} has no POSITION attribute")
    pos_index = attributes["POSITION"]
    positions = doc.accessor(pos_index, f"POSITION of {where}", ["VEC3"], _FLOAT)
    count = len(positions)
    for name, acc_index in attributes.items():
        acc = doc.item("accessors", acc_index, f"{where}.attributes.{name}")
        n = doc.field(acc, "count", "int", f"accessor {acc_index}", required=True)
        if n != count:
            raise doc.error(f"{where}: attribute {name} (accessor {acc_index}) has {n} elements but POSITION "
                            f"(accessor {pos_index}) has {count}; every attribute needs one per vertex")
    ignored = sorted(a for a in attributes if a.startswith(("JOINTS_", "WEIGHTS_", "COLOR_")))
    if ignored:
        doc.warn(f"{where}: attributes {', '.join(ignored)} are ignored (no skinning or vertex colours)")
    if prim.get("targets"):
        doc.warn(f"{where}: morph targets are ignored (the base shape is used)")
    indices = None
    if "indices" in prim:
        idx_index = doc.field(prim, "indices", "int", where)
        indices = doc.accessor(idx_index, f"indices of {where}", ["SCALAR"], _INDEX_TYPES)[:, 0].astype(np.int64)
        bad = indices >= count
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise doc.error(f"accessor {idx_index} (indices of {where}): index {int(indices[first])} at position "
                            f"{first} is out of range, the primitive has {count} vertices (POSITION accessor "
                            f"{pos_index}); {int(bad.sum())} of {len(indices)} indices are out of range")
    if mode < 4:
        doc.warn(f"{where} is made of {_MODES[mode]}, which have no surface to render; skipped")
        return None
    faces = _triangles(doc, mode, indices, count, where)
    # Degenerate triangles (a repeated vertex or zero area) are valid glTF; drop them (they carry no surface).
    p64 = positions.astype(np.float64)
    area2 = np.linalg.norm(np.cross(p64[faces[:, 1]] - p64[faces[:, 0]], p64[faces[:, 2]] - p64[faces[:, 0]]),
                           axis=1)
    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2]) \
        | (area2 <= 0.0)
    if degenerate.any():
        doc.warn(f"{where}: {int(degenerate.sum())} of {len(faces)} triangles are degenerate (zero area); dropped")
        faces = faces[~degenerate]
        if not len(faces):
            doc.warn(f"{where}: no triangle is left; skipped")
            return None
    normals = None
    if "NORMAL" in attributes:
        normals = doc.accessor(attributes["NORMAL"], f"NORMAL of {where}", ["VEC3"], _FLOAT).astype(np.float64)
        normals = _check_normals(doc, normals, p64, faces, f"accessor {attributes['NORMAL']} (NORMAL of {where})",
                                 repair_normals)
    tangents = None
    if "TANGENT" in attributes:
        what = f"accessor {attributes['TANGENT']} (TANGENT of {where})"
        tangents = doc.accessor(attributes["TANGENT"], f"TANGENT of {where}", ["VEC4"], _FLOAT).astype(np.float64)
        w = tangents[:, 3]
        odd_w = np.abs(np.abs(w) - 1.0) > 1e-3
        if odd_w.any():
            doc.warn(f"{what}: {int(odd_w.sum())} w components are not +-1 (first {w[odd_w][0]:g}); using their sign")
        tangents[:, 3] = np.where(w < 0, -1.0, 1.0)
        length = np.linalg.norm(tangents[:, :3], axis=1)
        if (length < 1e-6).any() or normals is None:
            doc.warn(f"{what}: {'zero-length tangents' if normals is not None else 'tangents without normals'}; "
                     "tangents will be generated instead")
            tangents = None
        else:
            tangents[:, :3] /= length[:, None]
    uvs = None
    key = f"TEXCOORD_{uv_set if uv_set is not None else 0}"  # untextured: keep set 0 (a map may be fitted)
    if key in attributes:
        uvs = doc.accessor(attributes[key], f"{key} of {where}", ["VEC2"], _UV_TYPES).astype(np.float64)
    elif uv_set is not None:
        raise doc.error(f"{where}: its material samples {key}, which the primitive does not have")
    material = doc.field(prim, "material", "int", where)
    if material is not None:
        doc.item("materials", material, f"{where}.material")
    return dict(name=mesh_name or f"mesh{mesh_index}", where=where, positions=p64, faces=faces,
                normals=normals, uvs=uvs, tangents=tangents, material=material)


def _check_normals(doc, normals, positions, faces, what, repair):
    """Zero-length normals: refuse (or repair); non-unit ones: renormalise with a warning."""
    length = np.linalg.norm(normals, axis=1)
    used = np.zeros(len(normals), bool)
    used[faces.ravel()] = True
    zero = (length < 1e-6) & used
    if zero.any():
        first = int(np.flatnonzero(zero)[0])
        if not repair:
            raise doc.error(f"{what}: {int(zero.sum())} normals have zero length, the first at vertex {first} "
                            f"({normals[first].tolist()}); a shading normal must be a unit vector "
                            "(load with repair_normals=True to replace them by face normals)")
        p0 = positions[faces[:, 0]]
        face_n = np.cross(positions[faces[:, 1]] - p0, positions[faces[:, 2]] - p0)
        acc = np.zeros_like(normals)
        for c in range(3):
            np.add.at(acc, faces[:, c], face_n)
        normals = normals.copy()
        normals[zero] = acc[zero]
        doc.warn(f"{what}: {int(zero.sum())} zero-length normals (first at vertex {first}) replaced by face normals")
        length = np.linalg.norm(normals, axis=1)
    off = (np.abs(length - 1.0) > 1e-3) & used
    if off.any():
        first = int(np.flatnonzero(off)[0])
        doc.warn(f"{what}: {int(off.sum())} normals are not unit length (first at vertex {first}, length "
                 f"{length[first]:.4g}); normalised")
    return normals / np.maximum(length, 1e-30)[:, None]


def _to_world(geo, world, doc):
    """Bake the node's world matrix into a primitive: points by M, normals by M^-T, tangents by M."""
    m3 = world[:3, :3]
    det = np.linalg.det(m3)
    if abs(det) < 1e-12:
        doc.warn(f"{geo['where']}: its node's world matrix is singular (a zero scale); skipped")
        return None
    p = geo["positions"] @ m3.T + world[:3, 3]
    faces = geo["faces"]
    normals, tangents = geo["normals"], geo["tangents"]
    if normals is not None:
        normals = normals @ np.linalg.inv(m3)  # (M^-T n)^T = n^T M^-1
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    if tangents is not None:
        t = tangents[:, :3] @ m3.T
        t -= normals * np.einsum("ij,ij->i", normals, t)[:, None]  # stay orthogonal to the new normal
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-30)
        # A mirroring matrix flips the handedness of the (T, B, N) frame.
        tangents = np.concatenate([t, tangents[:, 3:4] * np.sign(det)], axis=1)
    if det < 0:  # spec 3.7.4: a negative determinant reverses the winding order
        faces = faces[:, [0, 2, 1]]
    return dict(geo, positions=p, faces=faces, normals=normals, tangents=tangents)


def _flat(geo):
    """No NORMAL: split the vertices per triangle and give each its face normal (spec: flat normals)."""
    f = geo["faces"]
    p = geo["positions"][f].reshape(-1, 3)
    n = np.cross(p[1::3] - p[0::3], p[2::3] - p[0::3])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    out = dict(geo, positions=p, normals=np.repeat(n, 3, axis=0), faces=np.arange(len(p)).reshape(-1, 3))
    out["uvs"] = geo["uvs"][f].reshape(-1, 2) if geo["uvs"] is not None else None
    out["tangents"] = None  # regenerated from the flat frame when a normal map needs them
    return out


# ================================================================================= materials
def _texture_info(doc, info, where):
    """(texture index, texCoord set, KHR_texture_transform dict or None) of a textureInfo, checked."""
    index = doc.field(info, "index", "int", where, required=True)
    doc.item("textures", index, f"{where}.index")
    tex_coord = doc.field(info, "texCoord", "int", where, default=0)
    ext = doc.field(info, "extensions", "object", where, default={})
    transform = doc.field(ext, "KHR_texture_transform", "object", f"{where}.extensions")
    if transform is not None:
        tex_coord = doc.field(transform, "texCoord", "int", f"{where}.KHR_texture_transform", default=tex_coord)
    if tex_coord < 0:
        raise doc.error(f"{where}.texCoord must be >= 0, got {tex_coord}")
    return index, tex_coord, transform


def _material_slots(doc, material_index):
    """{slot: (textureInfo dict, where)} for the textures a material uses."""
    if material_index is None:
        return {}
    mat = doc.array("materials")[material_index]
    where = f"material {material_index}"
    pbr = doc.field(mat, "pbrMetallicRoughness", "object", where, default={})
    slots = {}
    for slot, (obj, key, w) in {"base_color": (pbr, "baseColorTexture", f"{where}.pbrMetallicRoughness"),
                                "metallic_roughness": (pbr, "metallicRoughnessTexture",
                                                       f"{where}.pbrMetallicRoughness"),
                                "normal": (mat, "normalTexture", where), "occlusion": (mat, "occlusionTexture", where),
                                "emissive": (mat, "emissiveTexture", where)}.items():
        info = doc.field(obj, key, "object", w)
        if info is not None:
            slots[slot] = (info, f"{w}.{key}")
    return slots


def _uv_set_for(doc, material_index):
    """The one TEXCOORD set a Mitsuba mesh can carry for this material (None: no texture)."""
    sets = {}
    for slot, (info, where) in _material_slots(doc, material_index).items():
        sets[slot] = _texture_info(doc, info, where)[1]
    if not sets:
        return None
    chosen = sets.get("base_color", sets.get("normal", next(iter(sets.values()))))
    others = sorted({s for s in sets.values() if s != chosen})
    if others:
        doc.warn(f"material {material_index}: its textures use TEXCOORD sets {sorted(set(sets.values()))}, but a "
                 f"Mitsuba mesh has one UV set; all are sampled with TEXCOORD_{chosen}")
    return chosen


def _uv_transform_matrix(doc, transform, where):
    """KHR_texture_transform as a 3x3 matrix: uv' = T(offset) R(rotation) S(scale) uv.

    R follows the extension's reference implementation: u' = u cos r + v sin r,
    v' = -u sin r + v cos r (counter-clockwise as seen in the image, v pointing down).
    """
    if transform is None:
        return None
    w = f"{where}.KHR_texture_transform"
    off = doc.field(transform, "offset", ("numbers", 2), w, default=[0.0, 0.0])
    rot = doc.field(transform, "rotation", "number", w, default=0.0)
    scale = doc.field(transform, "scale", ("numbers", 2), w, default=[1.0, 1.0])
    c, s = math.cos(rot), math.sin(rot)
    t = np.array([[1, 0, off[0]], [0, 1, off[1]], [0, 0, 1]], np.float64)
    r = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], np.float64)
    sc = np.diag([scale[0], scale[1], 1.0])
    return t @ r @ sc


class _Images:
    """Decodes each glTF image once per colour space (float32 linear), with the file's errors."""

    def __init__(self, doc):
        self.doc = doc
        self.cache = {}

    def get(self, index, colorspace, where):
        key = (index, colorspace)
        if key not in self.cache:
            data, name = self.doc.image_bytes(index, where)
            self.cache[key] = self._decode(data, name, colorspace)
        return self.cache[key]

    def _decode(self, data, name, colorspace):
        from PIL import Image

        try:
            with Image.open(io.BytesIO(data)) as im:
                im.load()
                if im.mode in ("L", "LA", "RGB", "RGBA", "P"):
                    # Fast path for 8-bit images: a 256-entry table decodes sRGB exactly (2048^2 maps load fast).
                    if im.mode == "P":
                        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
                    codes = np.asarray(im, dtype=np.uint8)
                    if codes.ndim == 2:
                        codes = codes[..., None]
                    out = codes.astype(np.float32) * np.float32(1.0 / 255.0)
                    if colorspace == "srgb":
                        colour = 3 if codes.shape[2] >= 3 else 1
                        out[..., :colour] = _SRGB_LUT[codes[..., :colour]]
                    return out
        except Exception as exc:  # PIL raises many types for truncated or foreign data
            raise AssetError(self.doc.path, f"{name} cannot be decoded ({exc.__class__.__name__}: {exc})") from None
        try:
            return image_from_bytes(data, name, colorspace)  # 16-bit and other modes
        except AssetError as exc:
            raise AssetError(self.doc.path, f"{name}: {exc.problem}") from None


class _MaterialBuilder:
    """glTF material -> instantiated Mitsuba BSDF (+ emitter radiance); one object per glTF material."""

    def __init__(self, doc, bsdf_kind, uv_ranges):
        self.doc, self.kind = doc, bsdf_kind
        self.images = _Images(doc)
        self.uv_ranges = uv_ranges  # material -> (uv min, uv max) over the primitives using it
        self.cache = {}

    # -- textures -------------------------------------------------------------------------------
    def _sampler(self, texture_index, uv_range, to_uv):
        doc = self.doc
        tex = doc.array("textures")[texture_index]
        sampler_index = doc.field(tex, "sampler", "int", f"texture {texture_index}")
        sampler = doc.item("samplers", sampler_index, f"texture {texture_index}.sampler") \
            if sampler_index is not None else {}
        w = f"sampler {sampler_index}"
        wrap_s = doc.field(sampler, "wrapS", "int", w, default=10497)
        wrap_t = doc.field(sampler, "wrapT", "int", w, default=10497)
        mag = doc.field(sampler, "magFilter", "int", w)
        for value, key in ((wrap_s, "wrapS"), (wrap_t, "wrapT")):
            if value not in _WRAP:
                raise doc.error(f"{w}.{key} is {value}, not a glTF wrap mode (10497, 33071, 33648)")
        if mag is not None and mag not in _FILTER:
            raise doc.error(f"{w}.magFilter is {mag}, not a glTF filter (9728, 9729)")
        wrap = _WRAP[wrap_s]
        if wrap_s != wrap_t and uv_range is not None:
            lo, hi = uv_range
            if to_uv is not None:  # the range the texture really sees: transform the box's corners
                corners = np.array([[lo[0], lo[1], 1], [hi[0], lo[1], 1], [lo[0], hi[1], 1], [hi[0], hi[1], 1]])
                tc = corners @ to_uv.T
                lo, hi = tc[:, :2].min(axis=0), tc[:, :2].max(axis=0)
            inside = (lo >= -1e-6) & (hi <= 1 + 1e-6)
            if inside[0]:
                wrap = _WRAP[wrap_t]
            elif not inside[1]:
                doc.warn(f"texture {texture_index}: wrapS {_WRAP[wrap_s]} and wrapT {_WRAP[wrap_t]} differ and "
                         f"both axes leave [0, 1]; Mitsuba has one wrap mode, using {wrap}")
        return wrap, _FILTER.get(mag, "bilinear")

    def _source(self, texture_index):
        tex = self.doc.array("textures")[texture_index]
        source = self.doc.field(tex, "source", "int", f"texture {texture_index}")
        if source is None:
            raise self.doc.error(f"texture {texture_index} has no 'source' image (extension-only sources such as "
                                 "KTX2/WebP are not supported)")
        self.doc.item("images", source, f"texture {texture_index}.source")
        return source

    def texture(self, material_index, info, where, colorspace, process):
        """A float bitmap texture object for a textureInfo; ``process(image) -> texels``."""
        index, _, transform = _texture_info(self.doc, info, where)
        source = self._source(index)
        image = self.images.get(source, colorspace, f"texture {index}.source")
        to_uv = _uv_transform_matrix(self.doc, transform, where)
        wrap, filt = self._sampler(index, self.uv_ranges.get(material_index), to_uv)
        texels = np.ascontiguousarray(process(image), dtype=np.float32)
        m4 = None
        if to_uv is not None:
            m4 = mi.ScalarTransform4f(np.array([[to_uv[0, 0], to_uv[0, 1], 0, to_uv[0, 2]],
                                                [to_uv[1, 0], to_uv[1, 1], 0, to_uv[1, 2]],
                                                [0, 0, 1, 0], [0, 0, 0, 1]], np.float32))
        return mi.load_dict(bitmap_texture(texels, "linear", filter_type=filt, wrap_mode=wrap, to_uv=m4))

    # -- materials ------------------------------------------------------------------------------
    def build(self, material_index):
        """(bsdf object, emitter radiance object or None)."""
        if material_index not in self.cache:
            self.cache[material_index] = self._build(material_index)
        return self.cache[material_index]

    def _build(self, mi_index):
        doc = self.doc
        mat = doc.array("materials")[mi_index] if mi_index is not None else {}
        where = f"material {mi_index}" if mi_index is not None else "the default material"
        pbr = doc.field(mat, "pbrMetallicRoughness", "object", where, default={})
        wp = f"{where}.pbrMetallicRoughness"
        base_factor = np.array(doc.field(pbr, "baseColorFactor", ("numbers", 4), wp, default=[1.0] * 4))
        metallic_f = doc.field(pbr, "metallicFactor", "number", wp, default=1.0)
        rough_f = doc.field(pbr, "roughnessFactor", "number", wp, default=1.0)
        emissive_f = np.array(doc.field(mat, "emissiveFactor", ("numbers", 3), where, default=[0.0] * 3))
        for name, value in (("baseColorFactor", base_factor), ("metallicFactor", metallic_f),
                            ("roughnessFactor", rough_f), ("emissiveFactor", emissive_f)):
            if np.any(np.asarray(value) < 0) or np.any(np.asarray(value) > 1):
                raise doc.error(f"{where}: {name} must lie in [0, 1], got {np.asarray(value).tolist()}")
        alpha_mode = doc.field(mat, "alphaMode", "string", where, default="OPAQUE")
        if alpha_mode not in ("OPAQUE", "MASK", "BLEND"):
            raise doc.error(f"{where}.alphaMode must be OPAQUE, MASK or BLEND, got {alpha_mode!r}")
        cutoff = doc.field(mat, "alphaCutoff", "number", where, default=0.5)
        if cutoff < 0:
            raise doc.error(f"{where}.alphaCutoff must be >= 0, got {cutoff}")
        double_sided = doc.field(mat, "doubleSided", "bool", where, default=False)
        ext = doc.field(mat, "extensions", "object", where, default={})
        strength_ext = doc.field(ext, "KHR_materials_emissive_strength", "object", f"{where}.extensions")
        strength = 1.0
        if strength_ext is not None:
            strength = doc.field(strength_ext, "emissiveStrength", "number",
                                 f"{where}.KHR_materials_emissive_strength", default=1.0)
            if strength < 0:
                raise doc.error(f"{where}: emissiveStrength must be >= 0, got {strength}")
        slots = _material_slots(doc, mi_index)
        params = {}
        alpha = float(base_factor[3])
        alpha_tex = None
        # Base colour: factor x texture (sRGB decoded), baked into float texels so the map can be fitted.
        if "base_color" in slots:
            info, w = slots["base_color"]
            params["base_color"] = self.texture(mi_index, info, w, "srgb",
                                                lambda im: _rgb(im) * base_factor[:3].astype(np.float32))
            if alpha_mode != "OPAQUE":
                alpha_tex = (info, w)
        else:
            params["base_color"] = {"type": "rgb", "value": base_factor[:3].tolist()}
        # Metallic-roughness: G is roughness, B metallic; two 1-channel maps with the factors multiplied in.
        if "metallic_roughness" in slots:
            info, w = slots["metallic_roughness"]
            params["roughness"] = self.texture(mi_index, info, w, "linear",
                                               lambda im: _channel(im, 1, w, doc) * np.float32(rough_f))
            params["metallic"] = self.texture(mi_index, info, w, "linear",
                                              lambda im: _channel(im, 2, w, doc) * np.float32(metallic_f))
        else:
            params["roughness"], params["metallic"] = float(rough_f), float(metallic_f)
        if "occlusion" in slots:
            info, w = slots["occlusion"]
            s = doc.field(info, "strength", "number", w, default=1.0)
            if not 0.0 <= s <= 1.0:
                raise doc.error(f"{w}.strength must lie in [0, 1], got {s}")
            params["occlusion"] = self.texture(mi_index, info, w, "linear", lambda im: _channel(im, 0, w, doc))
            params["occlusion_strength"] = float(s)
        if self.kind == "gltf_pbr":
            bsdf = {"type": "gltf_pbr", **params, "double_sided": bool(double_sided)}
        else:  # Mitsuba's principled, for comparisons (no occlusion; one-sided only)
            bsdf = {"type": "principled", "base_color": params["base_color"], "metallic": params["metallic"],
                    "roughness": params["roughness"]}
            if double_sided:
                bsdf = {"type": "twosided", "bsdf": bsdf}
        # Normal map: decode m = 2 rgb - 1, scale its xy (spec 3.9.3), renormalise, re-encode 0.5 m + 0.5.
        if "normal" in slots:
            info, w = slots["normal"]
            scale = doc.field(info, "scale", "number", w, default=1.0)
            bsdf = {"type": "normal_map", "bsdf": bsdf, "flip_y": False,
                    "normals": self.texture(mi_index, info, w, "linear", lambda im: _scaled_normals(im, scale))}
        # Alpha: MASK thresholds alpha at alphaCutoff; BLEND keeps alpha as coverage (stochastic transparency).
        if alpha_mode != "OPAQUE":
            if alpha_tex is not None:
                info, w = alpha_tex

                def opacity(im, mode=alpha_mode):
                    a = (im[..., -1] if im.shape[2] in (2, 4) else np.ones(im.shape[:2], np.float32)) * alpha
                    a = (a >= cutoff).astype(np.float32) if mode == "MASK" else a
                    return a[..., None]

                bsdf = {"type": "mask", "bsdf": bsdf, "opacity": self.texture(mi_index, info, w, "srgb", opacity)}
            else:
                a = float(alpha >= cutoff) if alpha_mode == "MASK" else alpha
                if a < 1.0:
                    bsdf = {"type": "mask", "bsdf": bsdf, "opacity": a}
        try:
            bsdf_object = mi.load_dict(bsdf)
        except Exception as exc:  # a plugin's own check (e.g. a texel out of range) -> the file's error
            raise doc.error(f"{where} cannot be built: {exc}") from None
        # Emission: emissiveFactor x emissiveTexture (sRGB) x KHR_materials_emissive_strength.
        radiance = None
        factor = emissive_f * strength
        if np.any(factor > 0):
            if "emissive" in slots:
                info, w = slots["emissive"]
                radiance = self.texture(mi_index, info, w, "srgb", lambda im: _rgb(im) * factor.astype(np.float32))
            else:
                # A dict, not an object: loaded inside the emitter, Mitsuba reads it as an illuminant (may exceed 1).
                radiance = {"type": "rgb", "value": factor.tolist()}
        return bsdf_object, radiance


def _rgb(image):
    if image.shape[2] >= 3:
        return image[..., :3]
    return np.repeat(image[..., :1], 3, axis=2)


def _channel(image, c, where, doc):
    if image.shape[2] in (1, 2):  # grey (+ alpha): the grey value stands for R, G and B alike
        return image[..., :1]
    return image[..., c:c + 1]


def _scaled_normals(image, scale):
    if scale == 1.0:  # nothing to scale: keep the texels (normal_map normalises the decoded vector itself)
        return _rgb(image)
    m = _rgb(image).astype(np.float32) * 2.0 - 1.0
    m[..., :2] *= np.float32(scale)
    length = np.linalg.norm(m, axis=2, keepdims=True)
    flat = length[..., 0] < 1e-8
    m = m / np.maximum(length, 1e-8)
    m[flat] = (0.0, 0.0, 1.0)  # a black texel encodes no direction: take the unperturbed normal
    return m * 0.5 + 0.5


# ================================================================================= cameras & lights
def _rigid(world):
    """Rotation part (orthonormalised, scale removed) and translation of a world matrix."""
    u, _, vt = np.linalg.svd(world[:3, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1, 1, -1]) @ vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, world[:3, 3]
    return out


_HALF_TURN_Y = np.diag([-1.0, 1.0, -1.0, 1.0])  # glTF looks down -Z, Mitsuba down +Z


def _camera_dict(doc, cam_index, world, resolution, spp):
    cam = doc.array("cameras")[cam_index]
    where = f"camera {cam_index}"
    kind = doc.field(cam, "type", "string", where, required=True)
    to_world = mi.ScalarTransform4f((_rigid(world) @ _HALF_TURN_Y).astype(np.float32))
    if kind == "perspective":
        p = doc.field(cam, "perspective", "object", where, required=True)
        w = f"{where}.perspective"
        yfov = doc.field(p, "yfov", "number", w, required=True)
        znear = doc.field(p, "znear", "number", w, required=True)
        zfar = doc.field(p, "zfar", "number", w)
        aspect = doc.field(p, "aspectRatio", "number", w)
        if not 0 < yfov < math.pi:
            raise doc.error(f"{w}.yfov must lie in (0, pi), got {yfov}")
        if znear <= 0 or (zfar is not None and zfar <= znear) or (aspect is not None and aspect <= 0):
            raise doc.error(f"{w}: need 0 < znear < zfar and aspectRatio > 0, got znear {znear}, zfar {zfar}, "
                            f"aspectRatio {aspect}")
        film = _film(resolution, aspect)
        return {"type": "perspective", "fov": math.degrees(yfov), "fov_axis": "y", "near_clip": float(znear),
                "far_clip": float(zfar if zfar is not None else 1e5 * znear), "to_world": to_world,
                "film": film, "sampler": {"type": "independent", "sample_count": int(spp)}}
    if kind == "orthographic":
        o = doc.field(cam, "orthographic", "object", where, required=True)
        w = f"{where}.orthographic"
        xmag = doc.field(o, "xmag", "number", w, required=True)
        ymag = doc.field(o, "ymag", "number", w, required=True)
        znear = doc.field(o, "znear", "number", w, required=True)
        zfar = doc.field(o, "zfar", "number", w, required=True)
        if xmag == 0 or ymag == 0 or znear < 0 or zfar <= znear:
            raise doc.error(f"{w}: need xmag, ymag != 0 and 0 <= znear < zfar")
        # Mitsuba's orthographic camera spans x in [-1, 1]; scale it to xmag (y follows the film's aspect).
        m = _rigid(world) @ _HALF_TURN_Y @ np.diag([abs(xmag), abs(xmag), 1.0, 1.0])
        return {"type": "orthographic", "near_clip": float(znear), "far_clip": float(zfar),
                "to_world": mi.ScalarTransform4f(m.astype(np.float32)), "film": _film(resolution, abs(xmag / ymag)),
                "sampler": {"type": "independent", "sample_count": int(spp)}}
    raise doc.error(f"{where}.type must be 'perspective' or 'orthographic', got {kind!r}")


def _film(resolution, aspect=None):
    if isinstance(resolution, (tuple, list)):
        width, height = int(resolution[0]), int(resolution[1])
    else:
        r = int(resolution)
        a = aspect or 1.0
        width, height = (r, max(1, round(r / a))) if a >= 1 else (max(1, round(r * a)), r)
    if width < 1 or height < 1:
        raise ValueError(f"resolution must be positive, got {resolution!r}")
    return {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgb"}


def _auto_camera(lo, hi, resolution, spp, view, fov):
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    d = np.asarray(view, np.float64)
    d /= np.linalg.norm(d)
    distance = radius / math.sin(math.radians(fov) / 2) * 1.05  # the bounding sphere fits the smaller axis
    up = [0.0, 1.0, 0.0] if abs(d[1]) < 0.99 else [0.0, 0.0, -1.0]
    origin = centre + d * distance
    return {"type": "perspective", "fov": float(fov), "fov_axis": "smaller",
            "near_clip": float(max(distance - radius, 1e-3) * 0.5), "far_clip": float((distance + radius) * 2),
            "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(), target=centre.tolist(), up=up),
            "film": _film(resolution), "sampler": {"type": "independent", "sample_count": int(spp)}}


def _light_dict(doc, light_index, world, scale):
    lights = doc.field(doc.field(doc.json, "extensions", "object", "the glTF document", default={}),
                       "KHR_lights_punctual", "object", "extensions", default={})
    lights = doc.field(lights, "lights", "array", "KHR_lights_punctual", default=[])
    where = f"KHR_lights_punctual light {light_index}"
    if isinstance(light_index, bool) or not isinstance(light_index, int) or not 0 <= light_index < len(lights):
        raise doc.error(f"a node refers to {where}, but the file has {len(lights)} lights")
    light = lights[light_index]
    kind = doc.field(light, "type", "string", where, required=True)
    colour = np.array(doc.field(light, "color", ("numbers", 3), where, default=[1.0, 1.0, 1.0]))
    intensity = doc.field(light, "intensity", "number", where, default=1.0)
    if intensity < 0 or np.any(colour < 0):
        raise doc.error(f"{where}: intensity and colour must be >= 0")
    value = {"type": "rgb", "value": (colour * intensity * scale).tolist()}
    rigid = _rigid(world)
    if kind == "point":  # candela (lm/sr) -> radiant intensity
        return {"type": "point", "position": rigid[:3, 3].tolist(), "intensity": value}
    if kind == "spot":
        spot = doc.field(light, "spot", "object", where, default={})
        inner = doc.field(spot, "innerConeAngle", "number", f"{where}.spot", default=0.0)
        outer = doc.field(spot, "outerConeAngle", "number", f"{where}.spot", default=math.pi / 4)
        if not 0 <= inner < outer <= math.pi / 2:
            raise doc.error(f"{where}.spot: need 0 <= innerConeAngle < outerConeAngle <= pi/2, got {inner}, {outer}")
        return {"type": "spot", "intensity": value, "cutoff_angle": math.degrees(outer),
                "beam_width": math.degrees(inner), "to_world": mi.ScalarTransform4f((rigid @ _HALF_TURN_Y)
                                                                                    .astype(np.float32))}
    if kind == "directional":  # lux -> irradiance; the light shines down its node's -Z
        direction = -rigid[:3, 2]
        return {"type": "directional", "direction": direction.tolist(), "irradiance": value}
    raise doc.error(f"{where}.type must be point, spot or directional, got {kind!r}")


def _environment(option, has_lights):
    if option is None or option is False:
        return None
    if isinstance(option, str) and option == "auto":
        return None if has_lights else {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
    if isinstance(option, dict):
        return option
    if isinstance(option, (int, float)) and not isinstance(option, bool):
        return {"type": "constant", "radiance": {"type": "rgb", "value": [float(option)] * 3}}
    if isinstance(option, (tuple, list)) and len(option) == 3:
        return {"type": "constant", "radiance": {"type": "rgb", "value": [float(v) for v in option]}}
    path = Path(option)
    if not path.is_file():
        raise AssetError(path, "environment map not found")
    return {"type": "envmap", "filename": str(path)}


# ================================================================================= entry points
def read_gltf(path, scene=None, repair_normals=False):
    """Parse and check a glTF file: (Document, [primitive dicts in world space], cameras, lights).

    Each primitive dict has ``positions`` (N, 3), ``faces`` (F, 3), ``normals`` (N, 3), ``uvs`` (N, 2) or
    None, ``tangents`` (N, 4) or None (float64 / int64 numpy), ``material`` (index or None), ``name``
    and ``where`` (for messages), ``node``, ``mesh`` and ``primitive`` (the glTF indices it comes
    from); cameras and lights are lists of (glTF index, 4x4 world matrix).

    Problems of the container, buffers, accessors, meshes and nodes are found here (numpy only);
    those of materials, images, cameras and lights when ``load_gltf`` builds them; all before
    anything is rendered.
    """
    path = Path(path)
    doc_json, glb = read_container(path)
    doc = Document(path, doc_json, glb)
    order = _walk_nodes(doc, scene)
    geometries, cameras, lights = [], [], []
    uv_sets = {}
    for node_index, world in order:
        node = doc.array("nodes")[node_index]
        where = f"node {node_index}"
        if "camera" in node:
            cam = doc.field(node, "camera", "int", where)
            doc.item("cameras", cam, f"{where}.camera")
            cameras.append((cam, world))
        ext = doc.field(node, "extensions", "object", where, default={})
        light = doc.field(ext, "KHR_lights_punctual", "object", f"{where}.extensions")
        if light is not None:
            lights.append((doc.field(light, "light", "int", f"{where}.KHR_lights_punctual", required=True), world))
        if "mesh" not in node:
            continue
        mesh_index = doc.field(node, "mesh", "int", where)
        mesh = doc.item("meshes", mesh_index, f"{where}.mesh")
        prims = doc.field(mesh, "primitives", "array", f"mesh {mesh_index}", required=True)
        if not prims:
            raise doc.error(f"mesh {mesh_index} has no primitives")
        for p_index, prim in enumerate(prims):
            if not isinstance(prim, dict):
                raise doc.error(f"mesh {mesh_index} primitive {p_index} must be an object")
            material = doc.field(prim, "material", "int", f"mesh {mesh_index} primitive {p_index}")
            if material is not None:
                doc.item("materials", material, f"mesh {mesh_index} primitive {p_index}.material")
            if material not in uv_sets:
                uv_sets[material] = _uv_set_for(doc, material)
            geo = _read_primitive(doc, mesh_index, p_index, prim, uv_sets[material], repair_normals)
            if geo is None:
                continue
            geo = _to_world(geo, world, doc)
            if geo is None:
                continue
            if geo["normals"] is None:
                geo = _flat(geo)
            geo["name"] = f"{geo['name']}_n{node_index}_p{p_index}"
            geo["node"], geo["mesh"], geo["primitive"] = node_index, mesh_index, p_index  # provenance
            geometries.append(geo)
    if not geometries:
        raise doc.error("the scene has no triangle to render (no mesh, or only points/lines)")
    used_meshes = {doc.array("nodes")[i].get("mesh") for i, _ in order}
    unused = [i for i in range(len(doc.array("meshes"))) if i not in used_meshes]
    if unused:
        doc.warn(f"meshes {unused} are not part of the loaded scene (ignored)")
    _check_unused(doc)
    return doc, geometries, cameras, lights


def _check_unused(doc):
    """Warn about broken buffer views that nothing reads (used ones were checked when read)."""
    def view_of(obj):
        return obj.get("bufferView") if isinstance(obj, dict) and isinstance(obj.get("bufferView"), int) else None

    used = set()
    for acc in doc.array("accessors"):
        sparse = acc.get("sparse")
        parts = [acc] + ([sparse.get("indices"), sparse.get("values")] if isinstance(sparse, dict) else [])
        used.update(v for v in map(view_of, parts) if v is not None)
    used.update(v for v in map(view_of, doc.array("images")) if v is not None)
    doc.check_unused_views(used)


def _safe_id(text, taken):
    base = re.sub(r"[^A-Za-z0-9_]", "_", text) or "shape"
    name, k = base, 1
    while name in taken:
        k += 1
        name = f"{base}_{k}"
    taken.add(name)
    return name


def _shape_keys(geometries, taken) -> list[str]:
    """The scene-dict key (and Mitsuba id) of each primitive's shape, in order; ``gltf_provenance`` names them alike."""
    return [_safe_id(f"shape_{g['name']}", taken) for g in geometries]


def load_gltf(path, *, scene=None, camera=None, auto_camera=None, view=(0.0, 0.25, 1.0), fov=40.0,
              normalize=False, resolution=256, spp=64, integrator=None, max_depth=8, environment="auto",
              light_scale=1.0, repair_normals=False, bsdf="gltf_pbr", to_world=None) -> dict:
    """A Mitsuba scene dict for a glTF 2.0 file (see the module docstring for the options).

    Raises ``AssetError`` (file and problem in the message) for any broken file, before
    anything is rendered; odd but valid content loads with ``warnings.warn``.
    """
    if not isinstance(bsdf, dict) and bsdf not in ("gltf_pbr", "principled"):
        raise ValueError(f"bsdf must be 'gltf_pbr', 'principled' or a BSDF dict, got {bsdf!r}")
    placement = _placement_matrix(to_world)
    doc, geometries, cameras, lights = read_gltf(path, scene=scene, repair_normals=repair_normals)
    lo = np.min([g["positions"].min(axis=0) for g in geometries], axis=0)
    hi = np.max([g["positions"].max(axis=0) for g in geometries], axis=0)
    # normalize: one similarity transform (centre, then uniform scale) for shapes, cameras and lights.
    similarity = np.eye(4)
    if normalize:
        s = 1.0 / max(float(np.max(hi - lo)), 1e-12)
        similarity = np.diag([s, s, s, 1.0])
        similarity[:3, 3] = -s * (lo + hi) / 2
        for g in geometries:
            g["positions"] = g["positions"] * s + similarity[:3, 3]
        lo, hi = lo * s + similarity[:3, 3], hi * s + similarity[:3, 3]
    if placement is not None:
        # to_world: the model placed in a larger scene, after normalize (cameras and lights move too).
        for g in geometries:
            _transform_geometry(g, placement)
        similarity = placement @ similarity
        corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        moved = corners @ placement.T
        lo, hi = moved[:, :3].min(axis=0), moved[:, :3].max(axis=0)
    uv_ranges = {}
    for g in geometries:
        if g["uvs"] is not None:
            a, b = g["uvs"].min(axis=0), g["uvs"].max(axis=0)
            if g["material"] in uv_ranges:
                a0, b0 = uv_ranges[g["material"]]
                a, b = np.minimum(a, a0), np.maximum(b, b0)
            uv_ranges[g["material"]] = (a, b)
    # Camera: the file's (first, or the chosen one), unless auto_camera frames the box instead.
    if auto_camera is None:
        auto_camera = not cameras and camera is None
    if auto_camera:
        sensor = _auto_camera(lo, hi, resolution, spp, view, fov)
    else:
        if camera is not None:
            doc.item("cameras", camera, "the 'camera' option")
            chosen = [c for c in cameras if c[0] == camera]
            if not chosen:
                raise doc.error(f"camera {camera} is not attached to any node of the scene")
        else:
            chosen = cameras
        if not chosen:
            raise doc.error("the file has no camera (use auto_camera=True)")
        cam_index, world = chosen[0]
        sensor = _camera_dict(doc, cam_index, similarity @ world, resolution, spp)
    emitters = {}
    for k, (light_index, world) in enumerate(lights):
        emitters[f"light_{k}"] = _light_dict(doc, light_index, similarity @ world, light_scale)
    env = _environment(environment, bool(lights))
    # Last, the expensive part: images decoded, materials and meshes built.
    # A BSDF dict replaces every material (e.g. the mirror preset): no image is decoded then.
    shared_bsdf = mi.load_dict(bsdf) if isinstance(bsdf, dict) else None
    builder = None if shared_bsdf is not None else _MaterialBuilder(doc, bsdf, uv_ranges)
    result = {"type": "scene"}
    if isinstance(integrator, dict):
        result["integrator"] = integrator
    else:
        result["integrator"] = {"type": integrator or "path", "max_depth": int(max_depth)}
    taken = set()
    for key, g in zip(_shape_keys(geometries, taken), geometries):
        if shared_bsdf is not None:
            bsdf_object, radiance, needs_tangents = shared_bsdf, None, False
        else:
            bsdf_object, radiance = builder.build(g["material"])
            needs_tangents = _has_normal_map(doc, g["material"])
        result[key] = _mesh(doc, g, key, bsdf_object, radiance, needs_tangents)
    result["sensor"] = sensor
    for key, light in emitters.items():
        result[_safe_id(key, taken)] = light
    if env is not None:
        result["environment"] = env
    return result


def _placement_matrix(to_world):
    """``to_world`` (None, a ``mi.ScalarTransform4f`` or a 4x4 array) -> 4x4 float64 matrix or None."""
    if to_world is None:
        return None
    matrix = np.array(to_world.matrix if hasattr(to_world, "matrix") else to_world, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(matrix)) or np.linalg.det(matrix[:3, :3]) <= 0:
        raise ValueError("to_world must be a finite transform that keeps handedness (positive determinant)")
    return matrix


def _transform_geometry(g, matrix):
    """Move a primitive's vertices, normals (inverse transpose) and tangents by an affine matrix."""
    linear = matrix[:3, :3]
    g["positions"] = g["positions"] @ linear.T + matrix[:3, 3]
    if g.get("normals") is not None:
        n = g["normals"] @ np.linalg.inv(linear)
        g["normals"] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    if g.get("tangents") is not None:
        t = g["tangents"][:, :3] @ linear.T
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-30)
        g["tangents"] = np.concatenate([t, g["tangents"][:, 3:]], axis=1)


def _has_normal_map(doc, material_index):
    return "normal" in _material_slots(doc, material_index)


def _mesh(doc, g, key, bsdf_object, radiance, needs_tangents):
    """An in-memory mi.Mesh with the primitive's buffers, tangents as attributes, BSDF and emitter."""
    positions, faces, normals, uvs = g["positions"], g["faces"], g["normals"], g["uvs"]
    tangents = g["tangents"]
    if needs_tangents and uvs is None:
        doc.warn(f"{g['where']}: its material has a normal map but the primitive has no TEXCOORD; the map "
                 "cannot be placed and has no effect")
    if needs_tangents and tangents is None and uvs is not None:
        t, sign, invented = generate_tangents(positions, normals, uvs, faces)
        tangents = np.concatenate([t, sign[:, None]], axis=1)
        doc.warn(f"{g['where']}: normal map without TANGENT; generated MikkTSpace-style tangents"
                 + (f" ({invented} vertices had no UV gradient)" if invented else ""))
    props = mi.Properties()
    props["bsdf"] = bsdf_object
    if radiance is not None:
        props["emitter"] = mi.load_dict({"type": "area", "radiance": radiance})
    mesh = mi.Mesh(key, len(positions), len(faces), props, has_vertex_normals=True,
                   has_vertex_texcoords=uvs is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(positions.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    params["vertex_normals"] = mi.Float(normals.astype(np.float32).ravel())
    if uvs is not None:
        params["vertex_texcoords"] = mi.Float(uvs.astype(np.float32).ravel())
    params.update()
    if tangents is not None:
        mesh.add_attribute("vertex_tangent", 3, mi.Float(tangents[:, :3].astype(np.float32).ravel()))
        mesh.add_attribute("vertex_bitangent_sign", 1, mi.Float(tangents[:, 3].astype(np.float32)))
    return mesh


# ================================================================================= provenance
class Slot:
    """Where a ``gltf_pbr`` parameter comes from in a glTF material (what ``_MaterialBuilder`` reads)."""

    def __init__(self, texture: str, factor: str | None, channels: tuple, colorspace: str, in_pbr: bool):
        self.texture = texture          # the textureInfo's key: "metallicRoughnessTexture"
        self.factor = factor            # the factor multiplied into the texels, None where there is none
        self.channels = channels        # the image channels the parameter reads: (1,) = G
        self.colorspace = colorspace    # "srgb" (8-bit sRGB codes) or "linear"
        self.in_pbr = in_pbr            # under pbrMetallicRoughness (else on the material itself)

    def holder(self, material: dict) -> dict:
        """The JSON object holding the textureInfo and the factor ({} where the material has none)."""
        held = material.get("pbrMetallicRoughness", {}) if self.in_pbr else material
        return held if isinstance(held, dict) else {}

    def __repr__(self):
        return f"Slot({self.texture!r}, channels={self.channels})"


#: Scene parameter name (``<shape>.bsdf[.bsdf...].<name>.data|value``) -> its glTF slot. The loader bakes the
#: factor into the texels (texel = factor x texture), so a scene value is the product, in linear units.
PARAMETER_SLOTS = {
    "base_color": Slot("baseColorTexture", "baseColorFactor", (0, 1, 2), "srgb", True),
    "roughness": Slot("metallicRoughnessTexture", "roughnessFactor", (1,), "linear", True),
    "metallic": Slot("metallicRoughnessTexture", "metallicFactor", (2,), "linear", True),
    "occlusion": Slot("occlusionTexture", None, (0,), "linear", False),
    "normals": Slot("normalTexture", None, (0, 1, 2), "linear", False),
}


class ShapeSource:
    """The glTF origin of one shape of a loaded scene."""

    def __init__(self, key, node, mesh, primitive, material):
        self.key, self.node, self.mesh, self.primitive, self.material = key, node, mesh, primitive, material

    def __repr__(self):
        return (f"ShapeSource({self.key!r}, node={self.node}, mesh={self.mesh}, primitive={self.primitive}, "
                f"material={self.material})")


class ParameterSource:
    """The glTF origin of one scene parameter: material, slot, texture (None: a factor), parameter name."""

    def __init__(self, key, shape, material, name, slot, texture):
        self.key, self.shape, self.material, self.name, self.slot, self.texture = \
            key, shape, material, name, slot, texture

    def __repr__(self):
        return (f"ParameterSource({self.key!r}, material={self.material}, {self.name!r} in "
                f"{self.slot.texture if self.texture is not None else self.slot.factor}, texture={self.texture})")


class GltfProvenance:
    """Which glTF node, mesh, primitive and material produced each shape and parameter of ``load_gltf``'s scene.

    ``shapes``: {shape key: ShapeSource}, in the scene dict's order. ``parameter(key)`` reads a key as
    ``mi.traverse(mi.load_dict(scene))`` names it: the shape's key first (a material shared by several
    primitives is one BSDF object, which Mitsuba lists under the first shape that uses it; any of
    them names the same material), then the BSDF's wrappers (``normal_map``, ``mask``, ``twosided``),
    then the parameter's name and ``data`` (a texture) or ``value`` (a constant).
    """

    def __init__(self, path, json_doc, shapes, bsdf):
        self.path, self.json, self.shapes, self.bsdf = Path(path), json_doc, shapes, bsdf

    def material_of(self, shape_key):
        return self.shapes[shape_key].material

    def parameter(self, key: str) -> ParameterSource:
        """The source of a scene parameter key; ``KeyError`` (with the reason) when it has no glTF slot."""
        parts = key.split(".")
        shape = self.shapes.get(parts[0])
        if shape is None:
            raise KeyError(f"{key}: no shape {parts[0]!r} in the scene loaded from {self.path.name}")
        if len(parts) < 4 or parts[1] != "bsdf" or parts[-1] not in ("data", "value"):
            what = "emission" if len(parts) > 1 and parts[1] == "emitter" else "this parameter"
            raise KeyError(f"{key}: {what} has no glTF material slot that pbrfit writes")
        if isinstance(self.bsdf, dict):
            raise KeyError(f"{key}: the scene was loaded with a bsdf dict that replaces every material")
        name = parts[-2]
        slot = PARAMETER_SLOTS.get(name)
        if slot is None:
            raise KeyError(f"{key}: {name!r} has no glTF material slot (writable: {', '.join(PARAMETER_SLOTS)})")
        if shape.material is None:
            raise KeyError(f"{key}: {shape.key} has glTF's default material (no material in the file to write)")
        material = self.json["materials"][shape.material]
        info = slot.holder(material).get(slot.texture)
        texture = info.get("index") if isinstance(info, dict) else None
        return ParameterSource(key, shape.key, shape.material, name, slot, texture)


def gltf_provenance(path, **options) -> GltfProvenance:
    """The provenance of ``load_gltf(path, **options)``'s scene, recomputed from the file and the options.

    Reads and checks the geometry like the loader (the same shapes, in the same order, with the same
    keys) but decodes no image; options that only place cameras or lights are accepted and ignored.
    """
    import inspect

    bound = inspect.signature(load_gltf).bind(path, **options)  # unknown options: TypeError, like load_gltf
    bound.apply_defaults()
    args = bound.arguments
    doc, geometries, _, _ = read_gltf(path, scene=args["scene"], repair_normals=args["repair_normals"])
    keys = _shape_keys(geometries, set())
    shapes = {k: ShapeSource(k, g["node"], g["mesh"], g["primitive"], g["material"]) for k, g in zip(keys, geometries)}
    return GltfProvenance(path, doc.json, shapes, args["bsdf"])
