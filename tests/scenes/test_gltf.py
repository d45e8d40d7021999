"""scenes.load_gltf: real glTF models load and render as expected; every broken file is refused clearly."""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

import materials  # noqa: F401  (first: libLLVM, variant, plugins)
import mitsuba as mi

from gltf_fixtures import QUAD_POSITIONS, add_attribute, glb_bytes, png_bytes, quad, with_texture, write_glb, write_gltf
from scenes import AssetError
from scenes.gltf import load_gltf, read_gltf
from scenes.images import read_image, write_image
from scenes.mikktspace import generate_tangents

pytestmark = pytest.mark.filterwarnings("ignore:has_property:DeprecationWarning")


def _load(path, **kw):
    """load_gltf with the warnings it gives, as a list of strings."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = load_gltf(path, **kw)
    return scene, [str(w.message) for w in caught if "has_property" not in str(w.message)]


def _shapes(scene):
    return {k: v for k, v in scene.items() if k.startswith("shape_")}


def _mesh_arrays(mesh):
    p = mi.traverse(mesh)
    out = {"positions": np.array(p["vertex_positions"]).reshape(-1, 3),
           "faces": np.array(p["faces"]).reshape(-1, 3), "normals": np.array(p["vertex_normals"]).reshape(-1, 3)}
    if "vertex_texcoords" in p:
        out["uvs"] = np.array(p["vertex_texcoords"]).reshape(-1, 2)
    return out


def _ortho(centre, half, width, height=None, spp=4, direction=(0, 0, 1)):
    """An orthographic camera looking at ``centre`` from ``direction``, covering +-half."""
    eye = np.asarray(centre, float) + 5 * np.asarray(direction, float)
    to_world = mi.ScalarTransform4f().look_at(origin=eye.tolist(), target=list(centre), up=[0, 1, 0]) \
        @ mi.ScalarTransform4f().scale([half, half, 1])
    return {"type": "orthographic", "to_world": to_world, "near_clip": 0.1, "far_clip": 20.0,
            "film": {"type": "hdrfilm", "width": width, "height": height or width},
            "sampler": {"type": "independent", "sample_count": spp}}


def _render(scene, seed=0):
    return np.array(mi.render(mi.load_dict(scene), seed=seed))


def _corr(a, b):
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


def _resize(image, size):
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(image[..., c]).resize((size, size), Image.BILINEAR))
                     for c in range(image.shape[2])], axis=-1)


# ============================================================================ real models
BOX_FORMS = [("BoxTextured-glTF", "BoxTextured.gltf"), ("BoxTextured-glTF-Binary", "BoxTextured.glb"),
             ("BoxTextured-glTF-Embedded", "BoxTextured.gltf")]


@pytest.mark.parametrize("folder,name", BOX_FORMS)
def test_box_textured_bbox_and_logo_right_side_up(shared_asset, tmp_path, folder, name):
    """All three BoxTextured forms: bbox from the accessors' min/max, the Cesium logo upright on the +Z face."""
    path = shared_asset("gltf", "valid", folder, name)
    scene, _ = _load(path)
    (mesh,) = _shapes(scene).values()
    arrays = _mesh_arrays(mesh)
    # The accessor says [-0.5, 0.5]^3; the root node's matrix swaps Y and Z (a rotation), so the box stays put.
    np.testing.assert_allclose(arrays["positions"].min(0), [-0.5] * 3, atol=1e-6)
    np.testing.assert_allclose(arrays["positions"].max(0), [0.5] * 3, atol=1e-6)
    # Which face shows the logo readable depends on the sampler: the .gltf form mirrors (MIRRORED_REPEAT) and
    # its +Z face, whose u runs 4 -> 3 left to right, reads correctly; the other two forms REPEAT, and their
    # -Z face (u 1 -> 2 left to right seen from behind) does. Either way the logo must never be upside down.
    doc, _, _, _ = read_gltf(path)
    wrap_s = doc.json["samplers"][0]["wrapS"]
    assert wrap_s in (10497, 33648)
    direction = (0, 0, 1) if wrap_s == 33648 else (0, 0, -1)
    # Look at that face straight on, under the default white sky (roughness 1, metallic 0: ~ base colour).
    scene["sensor"] = _ortho([0, 0, 0], 0.5, 48, spp=8, direction=direction)
    image = _render(scene)
    write_image(tmp_path / "box_front.png", image)
    logo = read_image(shared_asset("gltf", "valid", "BoxTextured-glTF", "CesiumLogoFlat.png"))[..., :3]
    expected = _resize(logo.astype(np.float32), 48).mean(-1)
    got = image.mean(-1)
    upright, flipped, mirrored = _corr(got, expected), _corr(got, expected[::-1]), _corr(got, expected[:, ::-1])
    assert upright > 0.9 and upright > flipped + 0.3 and upright > mirrored + 0.3, \
        f"logo correlation upright {upright:.3f}, upside down {flipped:.3f}, mirrored {mirrored:.3f} (see {tmp_path})"


def test_box_forms_agree(shared_asset):
    """.gltf + .bin, .glb and data URIs give the same geometry and texels."""
    arrays = []
    for folder, name in BOX_FORMS:
        scene, _ = _load(shared_asset("gltf", "valid", folder, name))
        (mesh,) = _shapes(scene).values()
        texels = np.array(mi.traverse(mesh)["bsdf.base_color.data"])
        arrays.append((_mesh_arrays(mesh), texels))
    for other, texels in arrays[1:]:
        for key in ("positions", "normals", "uvs", "faces"):
            np.testing.assert_array_equal(other[key], arrays[0][0][key], err_msg=key)
        np.testing.assert_array_equal(texels, arrays[0][1])


def test_duck_loads_with_its_texture_and_camera(shared_asset, tmp_path):
    path = shared_asset("models", "Duck", "Duck.glb")
    doc, geometries, cameras, _ = read_gltf(path)
    scene, _ = _load(path, resolution=40, spp=4)
    (mesh,) = _shapes(scene).values()
    # The world-space box equals the accessor's min/max pushed through the node matrices.
    acc = doc.json["accessors"][doc.json["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    corners = np.array([[x, y, z, 1] for x in (acc["min"][0], acc["max"][0]) for y in (acc["min"][1], acc["max"][1])
                        for z in (acc["min"][2], acc["max"][2])])
    world = _node_world(doc.json, _mesh_node(doc.json, 0)) @ corners.T
    lo, hi = _mesh_arrays(mesh)["positions"].min(0), _mesh_arrays(mesh)["positions"].max(0)
    np.testing.assert_allclose(lo, world[:3].min(1), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(hi, world[:3].max(1), rtol=1e-5, atol=1e-4)
    texels = np.array(mi.traverse(mesh)["bsdf.base_color.data"])
    assert texels.dtype == np.float32 and texels.shape[2] == 3, texels.shape
    assert cameras and scene["sensor"]["type"] == "perspective"
    image = _render(scene)
    write_image(tmp_path / "duck.png", image)
    # The duck is yellow: where it covers the picture, red and green exceed blue clearly.
    duck = image.sum(-1) < 2.5  # not the white sky
    assert duck.mean() > 0.02, f"the duck covers {duck.mean():.3f} of the frame"
    r, g, b = (image[duck][:, c].mean() for c in range(3))
    assert r > 1.5 * b and g > 1.2 * b, f"duck colour {r:.3f} {g:.3f} {b:.3f}"


def _mesh_node(doc, mesh):
    return next(i for i, n in enumerate(doc["nodes"]) if n.get("mesh") == mesh)


def _node_world(doc, index):
    """World matrix of a node, composed independently of the loader (matrices only; Duck uses them)."""
    parents = {c: i for i, n in enumerate(doc["nodes"]) for c in n.get("children", [])}
    m = np.eye(4)
    while index is not None:
        node = doc["nodes"][index]
        local = np.array(node["matrix"]).reshape(4, 4).T if "matrix" in node else np.eye(4)
        if "matrix" not in node:
            assert not {"rotation", "scale"} & set(node), "this helper handles matrices and translations only"
            local[:3, 3] = node.get("translation", [0, 0, 0])
        m = local @ m
        index = parents.get(index)
    return m


def test_water_bottle_materials_tangents_and_bbox(shared_asset):
    path = shared_asset("models", "WaterBottle", "WaterBottle.gltf")
    scene, messages = _load(path, resolution=16, spp=1)
    assert not any("TANGENT" in m for m in messages), messages  # the file has its tangents
    (mesh,) = _shapes(scene).values()
    params = mi.traverse(mesh)
    keys = set(params.keys())
    for key in ("bsdf.normals.data", "bsdf.bsdf.base_color.data", "bsdf.bsdf.roughness.data",
                "bsdf.bsdf.metallic.data", "bsdf.bsdf.occlusion.data", "emitter.radiance.data",
                "vertex_tangent", "vertex_bitangent_sign"):
        assert key in keys, f"{key} missing from {sorted(keys)}"
    assert params["bsdf.bsdf.roughness.data"].shape[2] == 1 and params["bsdf.bsdf.metallic.data"].shape[2] == 1
    # The node turns the bottle half a turn about Y: x and z change sign, the box is the accessor's.
    doc = json.loads(path.read_text())
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    pos = np.array(params["vertex_positions"]).reshape(-1, 3)
    np.testing.assert_allclose(pos.min(0), [-acc["max"][0], acc["min"][1], -acc["max"][2]], atol=1e-5)
    np.testing.assert_allclose(pos.max(0), [-acc["min"][0], acc["max"][1], -acc["min"][2]], atol=1e-5)
    # ORM: G (roughness) and B (metallic) of the same image, split into two maps.
    orm = read_image(path.parent / "WaterBottle_occlusionRoughnessMetallic.png", "linear")
    np.testing.assert_allclose(np.array(params["bsdf.bsdf.roughness.data"])[..., 0], orm[..., 1], atol=1e-6)
    np.testing.assert_allclose(np.array(params["bsdf.bsdf.metallic.data"])[..., 0], orm[..., 2], atol=1e-6)


def test_generated_tangents_match_the_water_bottle_file(shared_asset):
    """Our MikkTSpace-style generator reproduces the exporter's TANGENT (direction and handedness w)."""
    _, (geo,), _, _ = read_gltf(shared_asset("models", "WaterBottle", "WaterBottle.gltf"))
    tangent, sign, _ = generate_tangents(geo["positions"], geo["normals"], geo["uvs"], geo["faces"])
    ref = geo["tangents"]
    dot = np.einsum("ij,ij->i", tangent, ref[:, :3])
    assert (ref[:, 3] < 0).sum() > 10, "the file has mirrored UV islands (both handedness signs)"
    assert np.mean(sign == ref[:, 3]) > 0.99, f"handedness agrees on {np.mean(sign == ref[:, 3]):.3f} of vertices"
    assert np.median(dot) > 0.999 and np.mean(dot > 0.9) > 0.95, f"median cos {np.median(dot):.4f}"


def test_water_bottle_label_glows_in_the_dark(shared_asset, tmp_path):
    """No light at all: only the emissive label (a small clock readout) is non-zero in the picture."""
    path = shared_asset("models", "WaterBottle", "WaterBottle.gltf")
    scene, _ = _load(path, environment=None)
    _, (geo,), _, _ = read_gltf(path)
    # Where is the label? The emissive texels' UV centre, located on the mesh by barycentric interpolation.
    emissive = read_image(path.parent / "WaterBottle_emissive.png")
    rows, cols = np.nonzero(emissive.max(-1) > 0.1)
    uv = np.array([(cols.mean() + 0.5) / emissive.shape[1], (rows.mean() + 0.5) / emissive.shape[0]])
    point, normal = _surface_point(geo, uv)
    scene["sensor"] = _ortho(point.tolist(), 0.03, 48, spp=4, direction=normal)
    image = _render(scene)
    write_image(tmp_path / "label_dark.png", image * 4)
    lum = image.mean(-1)
    assert np.isfinite(image).all()
    # The readout's strokes are thin (sub-pixel here): pixels average to ~0.1-0.2 of the texels' 0.85.
    assert lum.max() > 0.08, f"the label is not lit: max {lum.max():.4f} (see {tmp_path})"
    assert (lum > 0.02).mean() > 0.01, f"the label covers {(lum > 0.02).mean():.4f} of the frame (see {tmp_path})"
    # Away from the label the bottle does not glow: the camera turned to the back sees nothing.
    scene["sensor"] = _ortho(point.tolist(), 0.03, 16, spp=2, direction=-normal)
    assert _render(scene).max() < 1e-3


def _surface_point(geo, uv):
    p, f, t = geo["positions"], geo["faces"], geo["uvs"]
    a, b, c = t[f[:, 0]], t[f[:, 1]], t[f[:, 2]]
    with np.errstate(divide="ignore", invalid="ignore"):  # UV-degenerate triangles give inf/nan: never inside
        return _barycentric(p, f, a, b, c, uv)


def _barycentric(p, f, a, b, c, uv):
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    l1 = ((uv[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (uv[1] - a[:, 1])) / det
    l2 = ((b[:, 0] - a[:, 0]) * (uv[1] - a[:, 1]) - (uv[0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    inside = np.flatnonzero((l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1))
    assert len(inside), "no triangle covers the label's UV"
    i = inside[0]
    point = (1 - l1[i] - l2[i]) * p[f[i, 0]] + l1[i] * p[f[i, 1]] + l2[i] * p[f[i, 2]]
    normal = np.cross(p[f[i, 1]] - p[f[i, 0]], p[f[i, 2]] - p[f[i, 0]])
    return point, normal / np.linalg.norm(normal)


def test_two_sided_plane_is_lit_from_both_sides(shared_asset, tmp_path):
    path = shared_asset("models", "TwoSidedPlane", "TwoSidedPlane.gltf")
    scene, _ = _load(path)
    (mesh,) = _shapes(scene).values()
    assert "vertex_tangent" in mi.traverse(mesh)
    brightness = []
    for direction in ((0, 1, 0.3), (0, -1, 0.3)):
        scene["sensor"] = _ortho([0, 0, 0], 0.5, 16, spp=4, direction=direction)
        image = _render(scene)
        write_image(tmp_path / f"plane_{direction[1]}.png", image)
        brightness.append(image.mean())
    # doubleSided: the back face is shaded like the front, not black.
    assert min(brightness) > 0.2 * max(brightness) and min(brightness) > 0.05, brightness


def test_texture_transform_rotation_points_at_the_correct_marker(shared_asset, tmp_path):
    """KHR_texture_transform test model: offsets show the check marks, the rotated arrow aims at the green marker."""
    path = shared_asset("gltf", "valid", "textureTransform", "TextureTransformTest.gltf")
    scene, _ = _load(path)
    doc = json.loads(path.read_text())
    nodes = {n["name"]: n for n in doc["nodes"]}
    # Top row: a quad showing yellow means the offset was ignored; green / blue / cyan are correct.
    for name, colour in (("Offset U", (0, 1, 0)), ("Offset V", (0, 0, 1)), ("Offset UV", (0, 1, 1))):
        centre = nodes[name]["translation"]
        scene["sensor"] = _ortho(centre, 0.15, 8, spp=2)
        mean = _render(scene).reshape(-1, 3).mean(0)
        on, off = mean[np.array(colour) == 1], mean[np.array(colour) == 0]
        assert on.min() > off.max() + 0.2, f"{name}: mean colour {mean}, expected {colour} (yellow: offset ignored)"
    # Rotation: the arrow runs from the quad's top-left corner (UV origin) towards the Correct marker.
    rot = nodes["Rotation"]["translation"]
    scene["sensor"] = _ortho(rot, 0.5, 96, spp=4)
    image = _render(scene)
    write_image(tmp_path / "rotation.png", image)
    dark = image.max(-1) < 0.15  # the black arrow
    rows, cols = np.nonzero(dark)
    assert len(rows) > 30, "no arrow found"
    xy = np.stack([(cols + 0.5) / 96 - 0.5, 0.5 - (rows + 0.5) / 96], axis=1)
    centred = xy - xy.mean(0)
    axis = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    angle = math.degrees(math.atan2(axis[1], axis[0])) % 180.0
    expected = {}
    for k in (4, 5, 6):  # the markers, children of the Rotation node; the UV origin is the corner (-0.5, 0.5)
        t = np.array(doc["nodes"][k]["translation"][:2]) - [-0.5, 0.5]
        expected[doc["nodes"][k]["name"]] = math.degrees(math.atan2(t[1], t[0])) % 180.0
    errors = {k: min(abs(angle - v), 180 - abs(angle - v)) for k, v in expected.items()}
    best = min(errors, key=errors.get)
    assert best == "Rotation - Correct" and errors[best] < 8, f"arrow axis {angle:.1f} deg vs markers {expected}"


def test_cameras_file_perspective_and_orthographic(shared_asset, tmp_path):
    """Cameras.gltf: the square's silhouette where an independent pinhole/orthographic projection puts it."""
    path = shared_asset("gltf", "valid", "cameras", "Cameras.gltf")
    res = 64
    _, (geo,), _, _ = read_gltf(path)
    corners = geo["positions"]
    for camera in (0, 1):
        scene, _ = _load(path, camera=camera, resolution=res, spp=4)
        scene["integrator"] = {"type": "depth"}
        scene["sensor"]["film"]["rfilter"] = {"type": "box"}  # the default Gaussian would blur the silhouette
        assert scene["sensor"]["type"] == ("perspective", "orthographic")[camera]
        mask = _render(scene)[..., 0] > 0
        write_image(tmp_path / f"camera{camera}.png", mask[..., None].astype(np.float32))
        # glTF camera at (0.5, 0.5, 3) looking down -Z with +Y up, +X right.
        rel = corners - [0.5, 0.5, 3.0]
        if camera == 0:
            f = 1 / math.tan(0.7 / 2)
            x, y = f * rel[:, 0] / -rel[:, 2], f * rel[:, 1] / -rel[:, 2]
        else:
            x, y = rel[:, 0], rel[:, 1]  # xmag = ymag = 1
        cols = (x + 1) / 2 * res
        rows = (1 - y) / 2 * res
        got_rows, got_cols = np.nonzero(mask)
        for got, want, what in ((got_cols.min(), cols.min(), "left"), (got_cols.max() + 1, cols.max(), "right"),
                                (got_rows.min(), rows.min(), "top"), (got_rows.max() + 1, rows.max(), "bottom")):
            assert abs(got - want) <= 1.5, f"camera {camera}: {what} edge at {got}, expected {want:.1f}"
        if camera == 0:  # the top edge is farther away: narrower than the bottom one
            top = mask[got_rows.min() + 1].sum()
            bottom = mask[got_rows.max() - 1].sum()
            assert top < bottom, (top, bottom)


def test_auto_camera_normalize_and_merge(shared_asset):
    path = shared_asset("models", "Duck", "Duck.glb")
    scene, _ = _load(path, auto_camera=True, normalize=True, resolution=24, spp=2)
    (mesh,) = _shapes(scene).values()
    pos = _mesh_arrays(mesh)["positions"]
    lo, hi = pos.min(0), pos.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-5)
    assert abs((hi - lo).max() - 1) < 1e-5, hi - lo
    image = _render(scene)
    assert image.shape == (24, 24, 3) and np.isfinite(image).all()
    assert (image.sum(-1) < 2.5).mean() > 0.1, "the auto camera does not frame the duck"
    # The shapes merge into another scene dict (a preset) as they are.
    preset = {"type": "scene", "integrator": {"type": "path"}, "sensor": scene["sensor"],
              "light": {"type": "constant"}, **_shapes(scene)}
    assert np.isfinite(_render(preset)).all()


# ============================================================================ real broken files
MALFORMED = [
    (("BoxBadNormals-glTF-Binary", "BoxBadNormals.glb"), ["accessor 1", "NORMAL", "zero length", "vertex 0"]),
    (("BoxWithInfinites-glTF-Binary", "BoxWithInfinites.glb"), ["accessor 2", "POSITION", "inf"]),
    (("IncorrectVertexArrays", "Cube.gltf"), ["mesh 1", "TruncatedCube", "35 vertices", "multiple of 3"]),
    (("IndexOutOfRange", "IndexOutOfRange.gltf"), ["accessor 0", "indices", "index 255", "24 vertices"]),
    (("IndexOutOfRange", "AllIndicesOutOfRange.gltf"), ["index 65535", "36 of 36"]),
    (("MissingBin", "BoxTextured.gltf"), ["buffer 0", "BoxTextured0.bin", "does not exist"]),
    (("TestNoRootNode", "NoScene.gltf"), ["'scene' is 0", "no scenes"]),
    (("TestNoRootNode", "SceneWithoutNodes.gltf"), ["scene 0 has no nodes"]),
]


@pytest.mark.parametrize("parts,needles", MALFORMED, ids=[m[0][1] for m in MALFORMED])
def test_malformed_assets_are_refused(shared_asset, parts, needles):
    path = shared_asset("gltf", "malformed", *parts)
    with pytest.raises(AssetError) as info:
        _load(path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    for needle in needles:
        assert needle in message, f"{needle!r} not in {message!r}"


def test_bad_normals_can_be_repaired(shared_asset):
    scene, messages = _load(shared_asset("gltf", "malformed", "BoxBadNormals-glTF-Binary", "BoxBadNormals.glb"),
                            repair_normals=True)
    assert any("replaced by face normals" in m for m in messages), messages
    assert any("not unit length" in m for m in messages), messages  # the (0, -0.1, 0) ones
    (mesh,) = _shapes(scene).values()
    n = _mesh_arrays(mesh)["normals"]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)


# ============================================================================ synthetic files
def _refused(path, *needles, **kw):
    with pytest.raises(AssetError) as info:
        _load(path, **kw)
    message = str(info.value)
    assert str(path) in message, message
    for needle in needles:
        assert needle in message, f"{needle!r} not in {message!r}"
    return message


def test_quad_loads_in_all_three_containers(tmp_path):
    doc, blob = quad()
    paths = [write_gltf(tmp_path, doc, blob), write_gltf(tmp_path, doc, blob, name="embedded.gltf", embed=True),
             write_glb(tmp_path, doc, blob)]
    for path in paths:
        scene, messages = _load(path, resolution=8, spp=1)
        assert not messages, messages
        arrays = _mesh_arrays(next(iter(_shapes(scene).values())))
        np.testing.assert_allclose(arrays["positions"], QUAD_POSITIONS)
        np.testing.assert_allclose(arrays["uvs"], [[0, 1], [1, 1], [1, 0], [0, 0]])  # unchanged, no v flip


@pytest.mark.parametrize("mangle,needles", [
    (lambda text: text[:-7], ["invalid JSON", "line 1"]),
    (lambda text: "[1, 2]", ["must be a JSON object"]),
    (lambda text: text.replace('"2.0"', '"1.0"'), ["version '1.0'"]),
    (lambda text: text.replace('"count": 4', '"count": "4"', 1), ["count must be an integer", '"4"']),
    (lambda text: text.replace('"nodes": [{"mesh": 0}]', '"nodes": {"mesh": 0}'), ["'nodes' must be an array"]),
    (lambda text: text.replace('"mesh": 0', '"mesh": 3'), ["node 0.mesh refers to mesh 3", "1 meshes"]),
    (lambda text: text.replace('"asset": {"version": "2.0"}',
                               '"asset": {"version": "2.0"}, "extensionsRequired": ["KHR_draco_mesh_compression"]'),
     ["requires the extension(s) KHR_draco_mesh_compression"]),
    (lambda text: text.replace('"componentType": 5126', '"componentType": 5130', 1), ["unknown componentType 5130"]),
    (lambda text: text.replace('"type": "VEC3"', '"type": "VEC2"', 1), ["POSITION", "must be of type VEC3"]),
    (lambda text: text.replace('"nodes": [{"mesh": 0}]', '"nodes": [{"mesh": 0, "children": [1]}, {"children": [0]}]'),
     ["cycle", "own ancestor"]),
    (lambda text: text.replace('"nodes": [{"mesh": 0}]', '"nodes": [{"mesh": 0, "children": [0]}]'),
     ["node 0 lists itself"]),
    (lambda text: text.replace('"nodes": [{"mesh": 0}]',
                               '"nodes": [{"children": [2]}, {"children": [2]}, {"mesh": 0}]'),
     ["node 2 is a child of both node 0 and node 1"]),
    (lambda text: text.replace('"nodes": [{"mesh": 0}]', '"nodes": [{"mesh": 0, "rotation": [0, 0, 0, 0]}]'),
     ["node 0.rotation", "zero quaternion"]),
    (lambda text: text.replace('"nodes": [{"mesh": 0}]', '"nodes": [{"mesh": 0, "scale": [1, "a", 1]}]'),
     ["node 0.scale must be an array of 3 finite numbers"]),
    (lambda text: text.replace('"mode": 4', '"mode": 9') if '"mode"' in text else
     text.replace('"attributes"', '"mode": 9, "attributes"'), ["mode 9", "not a glTF primitive mode"]),
])
def test_broken_json_is_refused(tmp_path, mangle, needles):
    doc, blob = quad()
    path = write_gltf(tmp_path, doc, blob)
    path.write_text(mangle(path.read_text()))
    _refused(path, *needles)


def test_buffer_view_past_the_end_of_the_buffer(tmp_path):
    doc, blob = quad()
    doc["bufferViews"][1]["byteOffset"] = len(blob) - 8
    _refused(write_gltf(tmp_path, doc, blob), "bufferView 1", "runs past the end of buffer 0")


def test_accessor_past_the_end_of_its_view(tmp_path):
    doc, blob = quad()
    doc["accessors"][0]["count"] = 40
    doc["accessors"][1]["count"] = 40
    doc["accessors"][2]["count"] = 40
    _refused(write_gltf(tmp_path, doc, blob), "accessor 0", "needs bytes 0..480 of bufferView 0")


def test_buffer_shorter_than_declared(tmp_path):
    doc, blob = quad()
    path = write_gltf(tmp_path, doc, blob)
    (tmp_path / "quad.bin").write_bytes(blob[:40])
    _refused(path, "buffer 0 declares byteLength", "only 40 bytes")


def test_bad_data_uri(tmp_path):
    doc, blob = quad()
    path = write_gltf(tmp_path, doc, blob, embed=True)
    text = path.read_text().replace("base64,", "base64,%%%")
    path.write_text(text)
    _refused(path, "buffer 0", "base64")


@pytest.mark.parametrize("value,needle", [(float("nan"), "is nan"), (float("inf"), "is inf")])
def test_nan_and_inf_in_accessors(tmp_path, value, needle):
    normals = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
    normals[2, 1] = value
    doc, blob = quad(normals=normals)
    _refused(write_gltf(tmp_path, doc, blob), "accessor 1 (NORMAL", "element 2 component 1", needle)


def test_missing_and_unreadable_images(tmp_path):
    doc, blob = quad()
    textured = with_texture(doc, "nowhere.png")
    _refused(write_gltf(tmp_path, textured, blob), "image 0", "nowhere.png", "does not exist")
    textured = with_texture(doc, "broken.png")
    path = write_gltf(tmp_path, textured, blob, name="broken.gltf", files={"broken.png": b"\x89PNG\r\n\x1a\nrubbish"})
    _refused(path, "image 0 (broken.png) cannot be decoded")
    good = png_bytes(np.full((4, 4, 3), 200))
    path = write_gltf(tmp_path, textured, blob, name="truncated.gltf", files={"broken.png": good[: len(good) // 2]})
    _refused(path, "image 0 (broken.png) cannot be decoded")


@pytest.mark.parametrize("kw,needles", [
    (dict(magic=b"glTX"), ["not a GLB file", "magic"]),
    (dict(version=1), ["GLB version 1"]),
    (dict(length_delta=100), ["declares", "truncated"]),
])
def test_broken_glb_headers(tmp_path, kw, needles):
    doc, blob = quad()
    _refused(write_glb(tmp_path, doc, blob, **kw), *needles)


def test_broken_glb_chunks(tmp_path):
    doc, blob = quad()
    data = bytearray(glb_bytes(doc, blob))
    # The JSON chunk claims to be longer than the file.
    bad = bytearray(data)
    bad[12:16] = (len(data)).to_bytes(4, "little")
    path = tmp_path / "chunk.glb"
    path.write_bytes(bytes(bad))
    _refused(path, "GLB chunk 0", "past the end of the file")
    # The first chunk is not JSON.
    bad = bytearray(data)
    bad[16:20] = (0x004E4942).to_bytes(4, "little")
    path.write_bytes(bytes(bad))
    _refused(path, "first GLB chunk must be the JSON chunk")
    # Truncated in the middle of the binary chunk (header fixed up so that only the chunk is wrong).
    cut = bytearray(data[:-16])
    cut[8:12] = len(cut).to_bytes(4, "little")
    path.write_bytes(bytes(cut))
    _refused(path, "GLB chunk 1", "past the end of the file")
    path.write_bytes(b"glTF\x02\x00")
    _refused(path, "truncated")


def test_odd_but_valid_files_load_with_warnings(tmp_path):
    # A degenerate triangle (repeated vertex), a non-unit quaternion, unit-less normals, an unused broken view.
    indices = np.array([0, 1, 2, 0, 2, 3, 1, 1, 2], np.uint16)
    normals = np.tile(np.array([0, 0, 2], np.float32), (4, 1))
    doc, blob = quad(indices=indices, normals=normals)
    doc["nodes"][0]["rotation"] = [0, 0, 0, 2]
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob) - 4, "byteLength": 64})
    doc["meshes"].append(doc["meshes"][0])  # a mesh no node uses
    scene, messages = _load(write_gltf(tmp_path, doc, blob), resolution=8, spp=1)
    for needle in ("1 of 3 triangles are degenerate", "not a unit quaternion", "not unit length",
                   "unused bufferView 4", "meshes [1] are not part of the loaded scene"):
        assert any(needle in m for m in messages), f"no warning with {needle!r}: {messages}"
    arrays = _mesh_arrays(next(iter(_shapes(scene).values())))
    assert len(arrays["faces"]) == 2
    np.testing.assert_allclose(np.linalg.norm(arrays["normals"], axis=1), 1, atol=1e-6)


def test_missing_normals_give_flat_split_vertices(tmp_path):
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    indices = np.array([0, 1, 2, 0, 3, 1], np.uint32)
    doc, blob = quad(positions=positions, normals=None, uvs=None, indices=indices)
    scene, _ = _load(write_gltf(tmp_path, doc, blob), resolution=8, spp=1)
    arrays = _mesh_arrays(next(iter(_shapes(scene).values())))
    assert len(arrays["positions"]) == 6, "vertices are split per triangle"
    np.testing.assert_allclose(arrays["normals"][:3], [[0, 0, 1]] * 3, atol=1e-6)
    np.testing.assert_allclose(arrays["normals"][3:], [[0, 1, 0]] * 3, atol=1e-6)  # (0, 3, 1) winds about +Y


def test_strips_fans_and_lines(tmp_path):
    # A strip 0-1-3-2 and a fan 0-1-2-3 over the quad's corners both make the same two front-facing triangles.
    for mode, order in ((5, [0, 1, 3, 2]), (6, [0, 1, 2, 3])):
        doc, blob = quad(indices=np.array(order, np.uint8), mode=mode)
        scene, _ = _load(write_gltf(tmp_path, doc, blob, name=f"m{mode}.gltf"), resolution=8, spp=1)
        arrays = _mesh_arrays(next(iter(_shapes(scene).values())))
        p, f = arrays["positions"], arrays["faces"]
        face_n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
        assert len(f) == 2 and (face_n[:, 2] > 0).all(), f"mode {mode}: faces {f.tolist()}"
    doc, blob = quad(indices=np.array([0, 1, 1, 2], np.uint16), mode=1)
    _refused(write_gltf(tmp_path, doc, blob, name="lines.gltf"), "no triangle to render")


def test_interleaved_normalized_and_sparse_accessors(tmp_path):
    doc, blob = quad()
    # Interleave POSITION and NORMAL in one view with byteStride 24.
    inter = np.concatenate([QUAD_POSITIONS, np.tile([0, 0, 1], (4, 1)).astype(np.float32)], axis=1)
    offset = len(blob)
    blob = blob + inter.tobytes()
    doc["bufferViews"].append({"buffer": 0, "byteOffset": offset, "byteLength": inter.nbytes, "byteStride": 24})
    doc["accessors"][0].update(bufferView=len(doc["bufferViews"]) - 1, byteOffset=0)
    doc["accessors"][1].update(bufferView=len(doc["bufferViews"]) - 1, byteOffset=12)
    # TEXCOORD_0 as normalized uint8.
    uv8 = np.array([[0, 255], [255, 255], [255, 0], [0, 0]], np.uint8)
    offset = len(blob)
    blob = blob + uv8.tobytes()
    doc["bufferViews"].append({"buffer": 0, "byteOffset": offset, "byteLength": uv8.nbytes})
    doc["accessors"][2].update(bufferView=len(doc["bufferViews"]) - 1, componentType=5121, normalized=True)
    # A sparse accessor lifting vertex 2 to z = 0.25 on top of the positions.
    sparse_idx, sparse_val = np.array([2], np.uint16), np.array([[0.5, 0.5, 0.25]], np.float32)
    offset = len(blob)
    blob = blob + sparse_idx.tobytes() + b"\0\0" + sparse_val.tobytes()
    doc["bufferViews"] += [{"buffer": 0, "byteOffset": offset, "byteLength": 2},
                           {"buffer": 0, "byteOffset": offset + 4, "byteLength": 12}]
    n = len(doc["bufferViews"])
    doc["accessors"][0]["sparse"] = {"count": 1, "indices": {"bufferView": n - 2, "componentType": 5123},
                                     "values": {"bufferView": n - 1}}
    doc["accessors"][0]["max"] = [0.5, 0.5, 0.25]
    doc["buffers"][0]["byteLength"] = len(blob)
    scene, messages = _load(write_gltf(tmp_path, doc, blob), resolution=8, spp=1)
    arrays = _mesh_arrays(next(iter(_shapes(scene).values())))
    expected = QUAD_POSITIONS.copy()
    expected[2, 2] = 0.25
    np.testing.assert_allclose(arrays["positions"], expected)
    np.testing.assert_allclose(arrays["uvs"], [[0, 1], [1, 1], [1, 0], [0, 0]])


def test_material_mapping(tmp_path):
    """Factors x textures, the ORM split, normal scale, occlusion strength, emission, alpha MASK, samplers."""
    doc, blob = quad()
    rng = np.random.default_rng(7)
    rgba = rng.integers(0, 256, (8, 8, 4)).astype(np.uint8)
    files = {"c.png": png_bytes(rgba), "orm.png": png_bytes(rgba[..., :3]),
             "n.png": png_bytes(np.tile(np.array([[[255, 128, 200]]], np.uint8), (4, 4, 1)))}
    doc["images"] = [{"uri": "c.png"}, {"uri": "orm.png"}, {"uri": "n.png"}]
    doc["samplers"] = [{"magFilter": 9728, "wrapS": 33071, "wrapT": 33071}]
    doc["textures"] = [{"source": 0, "sampler": 0}, {"source": 1}, {"source": 2}]
    doc["materials"] = [{
        "pbrMetallicRoughness": {"baseColorFactor": [0.5, 1, 1, 1], "baseColorTexture": {"index": 0},
                                 "metallicFactor": 0.5, "roughnessFactor": 0.8,
                                 "metallicRoughnessTexture": {"index": 1}},
        "normalTexture": {"index": 2, "scale": 0.5}, "occlusionTexture": {"index": 1, "strength": 0.7},
        "emissiveTexture": {"index": 0},
        "emissiveFactor": [1, 0.5, 0], "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 3}},
        "alphaMode": "MASK", "alphaCutoff": 0.4, "doubleSided": True}]
    doc["meshes"][0]["primitives"][0]["material"] = 0
    scene, _ = _load(write_gltf(tmp_path, doc, blob, files=files), resolution=8, spp=1)
    mesh = next(iter(_shapes(scene).values()))
    params = mi.traverse(mesh)
    base = read_image(tmp_path / "c.png")
    lin = read_image(tmp_path / "orm.png", "linear")
    # mask (Mitsuba names its child nested_bsdf) -> normal_map -> gltf_pbr
    assert "bsdf.opacity.data" in params and "bsdf.nested_bsdf.normals.data" in params, sorted(params.keys())
    np.testing.assert_allclose(np.array(params["bsdf.nested_bsdf.bsdf.base_color.data"]),
                               base[..., :3] * [0.5, 1, 1], atol=1e-6)
    pbr = "bsdf.nested_bsdf.bsdf."  # mask -> normal_map -> gltf_pbr
    np.testing.assert_allclose(np.array(params[pbr + "roughness.data"])[..., 0], lin[..., 1] * 0.8, atol=1e-6)
    np.testing.assert_allclose(np.array(params[pbr + "metallic.data"])[..., 0], lin[..., 2] * 0.5, atol=1e-6)
    np.testing.assert_allclose(np.array(params["bsdf.nested_bsdf.bsdf.occlusion.data"])[..., 0], lin[..., 0], atol=1e-6)
    assert abs(params["bsdf.nested_bsdf.bsdf.occlusion_strength"][0] - 0.7) < 1e-6
    opacity = np.array(params["bsdf.opacity.data"])[..., 0]
    np.testing.assert_array_equal(opacity, (rgba[..., 3] / 255.0 >= 0.4).astype(np.float32))
    # Normal: m = 2 rgb - 1 = (1, 0.0039, 0.568); xy scaled by 0.5, renormalised, re-encoded.
    m = np.array([255, 128, 200]) / 255 * 2 - 1
    m[:2] *= 0.5
    m /= np.linalg.norm(m)
    np.testing.assert_allclose(np.array(params["bsdf.nested_bsdf.normals.data"])[0, 0], m * 0.5 + 0.5, atol=1e-5)
    # Emission: emissiveFactor x emissive_strength x the texture (sRGB decoded).
    emission = base[..., :3] * [3, 1.5, 0]
    np.testing.assert_allclose(np.array(params["emitter.radiance.data"]), emission, atol=1e-5)
    # The sampler (nearest, clamp), seen through the emitter, which uses texture 0 too.
    si = mi.SurfaceInteraction3f()
    si.wi, si.n, si.sh_frame = mi.Vector3f(0, 0, 1), mi.Normal3f(0, 0, 1), mi.Frame3f(mi.Vector3f(0, 0, 1))
    for u, v, row, col in ((0.9 / 8, 0.5 / 8, 0, 0),  # 40% of the way to texel (0, 1): nearest gives (0, 0)
                           (-3.0, 7.5 / 8, 7, 0),  # far left, clamped to column 0
                           (5.0, 2.5 / 8, 2, 7)):  # far right, clamped to column 7
        si.uv = mi.Point2f(u, v)
        got = np.array(mesh.emitter().eval(si)).ravel()
        np.testing.assert_allclose(got, emission[row, col], atol=1e-5, err_msg=f"uv ({u}, {v})")


def test_texcoord_1_and_texture_transform(tmp_path):
    uv1 = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], np.float32)
    doc, blob = add_attribute(*quad(), "TEXCOORD_1", uv1, "VEC2")
    transform = {"offset": [0.25, 0.5], "rotation": 0.3, "scale": [2, 3]}
    doc = with_texture(doc, "t.png", texCoord=1, extensions={"KHR_texture_transform": transform})
    scene, _ = _load(write_gltf(tmp_path, doc, blob, files={"t.png": png_bytes(np.zeros((2, 2, 3)))}),
                     resolution=8, spp=1)
    mesh = next(iter(_shapes(scene).values()))
    np.testing.assert_allclose(_mesh_arrays(mesh)["uvs"], uv1)
    # The bitmap's to_uv maps (u, v) as the extension's reference: u' = 2u cos r + 3v sin r + 0.25, ...
    texture = mi.traverse(mesh)
    bitmap = next(k for k in texture.keys() if k.endswith("base_color.to_uv"))
    m = np.array(texture[bitmap].matrix)
    c, s = math.cos(0.3), math.sin(0.3)
    np.testing.assert_allclose(m[:2, :2], [[2 * c, 3 * s], [-2 * s, 3 * c]], atol=1e-6)
    np.testing.assert_allclose(m[:2, 2], [0.25, 0.5], atol=1e-6)


def test_lights_and_camera_conversion(tmp_path):
    doc, blob = quad()
    doc["extensionsUsed"] = ["KHR_lights_punctual"]
    doc["extensions"] = {"KHR_lights_punctual": {"lights": [
        {"type": "point", "color": [1, 0.5, 0.25], "intensity": 4},
        {"type": "spot", "intensity": 2, "spot": {"innerConeAngle": 0.2, "outerConeAngle": 0.5}},
        {"type": "directional", "intensity": 3}]}}
    half_turn_x = [1, 0, 0, 0]  # 180 degrees about X: the node's -Z becomes +Z
    doc["nodes"] = [{"children": [1, 2, 3, 4]}, {"mesh": 0},
                    {"translation": [1, 2, 3], "extensions": {"KHR_lights_punctual": {"light": 0}}},
                    {"translation": [0, 0, 2], "extensions": {"KHR_lights_punctual": {"light": 1}}},
                    {"rotation": half_turn_x, "extensions": {"KHR_lights_punctual": {"light": 2}}},
                    ]
    doc["nodes"][0]["children"].append(5)
    doc["nodes"].append({"translation": [0, 0, 3], "camera": 0})
    doc["cameras"] = [{"type": "perspective", "perspective": {"yfov": 0.5, "znear": 0.1, "aspectRatio": 2.0}}]
    scene, _ = _load(write_gltf(tmp_path, doc, blob), resolution=32, spp=1, light_scale=0.5)
    lights = sorted((k for k in scene if k.startswith("light_")))
    point, spot, sun = (scene[k] for k in lights)
    assert point["type"] == "point" and np.allclose(point["position"], [1, 2, 3])
    np.testing.assert_allclose(point["intensity"]["value"], [2, 1, 0.5])
    assert spot["type"] == "spot" and abs(spot["cutoff_angle"] - math.degrees(0.5)) < 1e-9
    assert abs(spot["beam_width"] - math.degrees(0.2)) < 1e-9
    spot_dir = np.array(spot["to_world"].matrix)[:3, 2]  # Mitsuba's spot shines down its local +Z
    np.testing.assert_allclose(spot_dir, [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(sun["direction"], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(sun["irradiance"]["value"], [1.5] * 3)
    assert "environment" not in scene, "a file with lights gets no default sky"
    sensor = scene["sensor"]
    assert sensor["fov_axis"] == "y" and abs(sensor["fov"] - math.degrees(0.5)) < 1e-9
    assert (sensor["film"]["width"], sensor["film"]["height"]) == (32, 16)
    cam = np.array(sensor["to_world"].matrix)
    np.testing.assert_allclose(cam[:3, 2], [0, 0, -1], atol=1e-6)  # looks down -Z like the glTF camera
    np.testing.assert_allclose(cam[:3, 1], [0, 1, 0], atol=1e-6)
    image = _render(scene)
    assert np.isfinite(image).all() and image.max() > 0


def test_normal_map_without_tangents_generates_them(tmp_path):
    doc, blob = quad()
    doc = with_texture(doc, "n.png", slot="normalTexture")
    scene, messages = _load(write_gltf(tmp_path, doc, blob, files={"n.png": png_bytes(np.full((2, 2, 3), 128))}),
                            resolution=8, spp=1)
    assert any("generated MikkTSpace-style tangents" in m for m in messages), messages
    params = mi.traverse(next(iter(_shapes(scene).values())))
    t = np.array(params["vertex_tangent"]).reshape(-1, 3)
    s = np.array(params["vertex_bitangent_sign"])
    # u grows along +X; v grows down the image = along -Y, so the bitangent (image up) is +Y = cross(+Z, +X).
    np.testing.assert_allclose(t, [[1, 0, 0]] * 4, atol=1e-6)
    np.testing.assert_array_equal(s, [1, 1, 1, 1])


def test_mirroring_node_flips_winding_and_handedness(tmp_path):
    doc, blob = add_attribute(*quad(), "TANGENT", np.tile([1, 0, 0, 1], (4, 1)), "VEC4")
    doc["nodes"][0]["scale"] = [-1, 1, 1]
    scene, _ = _load(write_gltf(tmp_path, doc, blob), resolution=8, spp=1)
    params = mi.traverse(next(iter(_shapes(scene).values())))
    p = np.array(params["vertex_positions"]).reshape(-1, 3)
    f = np.array(params["faces"]).reshape(-1, 3)
    n = np.array(params["vertex_normals"]).reshape(-1, 3)
    face_n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    assert (np.einsum("ij,ij->i", face_n, n[f[:, 0]]) > 0).all(), "winding must follow the normals"
    np.testing.assert_allclose(np.array(params["vertex_tangent"]).reshape(-1, 3), [[-1, 0, 0]] * 4, atol=1e-6)
    np.testing.assert_array_equal(np.array(params["vertex_bitangent_sign"]), [-1] * 4)


def test_deep_hierarchies_load_and_hidden_cycles_are_found(tmp_path):
    doc, blob = quad()
    depth = 3000  # deeper than Python's recursion limit: the walk must be iterative
    doc["nodes"] = [{"children": [i + 1], "translation": [0.001, 0, 0]} for i in range(depth)] + [{"mesh": 0}]
    scene, _ = _load(write_gltf(tmp_path, doc, blob), resolution=8, spp=1)
    pos = _mesh_arrays(next(iter(_shapes(scene).values())))["positions"]
    np.testing.assert_allclose(pos.mean(0), [0.001 * depth, 0, 0], atol=1e-3)
    # A cycle away from the scene's roots (1 -> 2 -> 1) is still a broken file.
    doc["nodes"] = [{"mesh": 0}, {"children": [2]}, {"children": [1]}]
    _refused(write_gltf(tmp_path, doc, blob, name="cycle.gltf"), "cycle", "1 -> 2 -> 1")


def test_scene_selection(tmp_path):
    doc, blob = quad()
    doc["nodes"] = [{"mesh": 0}, {"mesh": 0, "translation": [5, 0, 0]}]
    doc["scenes"] = [{"nodes": [0]}, {"nodes": [1]}]
    path = write_gltf(tmp_path, doc, blob)
    centre = lambda scene: _mesh_arrays(next(iter(_shapes(scene).values())))["positions"].mean(0)[0]  # noqa: E731
    assert abs(centre(_load(path, resolution=8, spp=1)[0])) < 1e-6  # "scene": 0
    assert abs(centre(_load(path, scene=1, resolution=8, spp=1)[0]) - 5) < 1e-6
    _refused(path, "the 'scene' option refers to scene 2", scene=2)
    del doc["scene"], doc["scenes"]  # no scenes: every root node
    scene, _ = _load(write_gltf(tmp_path, doc, blob, name="noscene.gltf"), resolution=8, spp=1)
    assert len(_shapes(scene)) == 2


def test_alpha_blend_and_constant_mask(tmp_path):
    doc, blob = quad()
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., 3] = [[0, 64], [128, 255]]
    doc = with_texture(doc, "a.png")
    doc["materials"][0]["alphaMode"] = "BLEND"
    scene, _ = _load(write_gltf(tmp_path, doc, blob, files={"a.png": png_bytes(rgba)}), resolution=8, spp=1)
    params = mi.traverse(next(iter(_shapes(scene).values())))
    # BLEND: opacity is alpha itself (coverage, stochastic transparency), not thresholded.
    np.testing.assert_allclose(np.array(params["bsdf.opacity.data"])[..., 0], rgba[..., 3] / 255.0, atol=1e-6)
    doc, blob = quad()
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 0.3]}, "alphaMode": "MASK"}]
    doc["meshes"][0]["primitives"][0]["material"] = 0
    scene, _ = _load(write_gltf(tmp_path, doc, blob, name="m.gltf"), resolution=8, spp=1)
    params = mi.traverse(next(iter(_shapes(scene).values())))
    assert float(np.array(params["bsdf.opacity.value"]).ravel()[0]) == 0.0, "alpha 0.3 < cutoff 0.5: cut out"


def test_mixed_texcoord_sets_and_wrap_modes_warn(tmp_path):
    doc, blob = quad()
    uv1_view = len(doc["bufferViews"])
    doc["bufferViews"].append(dict(doc["bufferViews"][2]))
    doc["accessors"].append(dict(doc["accessors"][2], bufferView=uv1_view))
    doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_1"] = len(doc["accessors"]) - 1
    doc = with_texture(doc, "t.png")
    doc["materials"][0]["occlusionTexture"] = {"index": 0, "texCoord": 1}
    doc["samplers"] = [{"wrapS": 33071, "wrapT": 10497}]
    doc["textures"][0]["sampler"] = 0
    doc["extensionsUsed"] = ["EXT_made_up"]
    _, messages = _load(write_gltf(tmp_path, doc, blob, files={"t.png": png_bytes(np.zeros((2, 2, 3)))}),
                        resolution=8, spp=1)
    assert any("TEXCOORD sets [0, 1]" in m and "TEXCOORD_0" in m for m in messages), messages
    assert any("optional extension(s) EXT_made_up" in m for m in messages), messages
    # The UVs stay inside [0, 1]: the differing wrap modes do not matter and give no warning.
    assert not any("wrapS" in m for m in messages), messages


def test_environment_options(tmp_path, shared_asset):
    doc, blob = quad()
    path = write_gltf(tmp_path, doc, blob)
    assert _load(path, resolution=8, spp=1)[0]["environment"]["type"] == "constant"  # auto: no lights
    assert "environment" not in _load(path, environment=None, resolution=8, spp=1)[0]
    assert _load(path, environment=0.5, resolution=8, spp=1)[0]["environment"]["radiance"]["value"] == [0.5] * 3
    with pytest.raises(AssetError, match="environment map not found"):
        load_gltf(path, environment=str(tmp_path / "none.exr"))
    env = shared_asset("envmaps", "neutral.jpg")
    scene, _ = _load(path, environment=str(env), resolution=8, spp=2)
    assert scene["environment"] == {"type": "envmap", "filename": str(env)}
    assert np.isfinite(_render(scene)).all()


def test_required_extensions_we_support_are_accepted(tmp_path):
    doc, blob = quad()
    doc = with_texture(doc, "t.png", extensions={"KHR_texture_transform": {"scale": [2, 2]}})
    doc["extensionsUsed"] = doc["extensionsRequired"] = ["KHR_texture_transform"]
    scene, messages = _load(write_gltf(tmp_path, doc, blob, files={"t.png": png_bytes(np.zeros((2, 2, 3)))}),
                            resolution=8, spp=1)
    assert not messages, messages
    assert len(_shapes(scene)) == 1
