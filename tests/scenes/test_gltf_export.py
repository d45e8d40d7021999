"""scenes.export_fitted_gltf: a fit's values written into the model as a .glb that the loader reads back as fitted.

Two models: WaterBottle (the course's asset; skipped when absent) and a procedural pair of quads whose
two materials share one occlusion-roughness-metallic texture. Every reload is strict: the loader must
accept the file without a single warning. Quantisation: a linear 8-bit texel is within 0.5/255 of the
fitted value, an sRGB one within 0.5/255 x 2.4/1.055 (the steepest slope of the sRGB decoding curve).
"""
from __future__ import annotations

import copy
import json
import warnings

import numpy as np
import pytest

import materials  # noqa: F401  (first: libLLVM, variant, plugins)
import mitsuba as mi

from gltf_fixtures import png_bytes, quad, write_gltf
from scenes import AssetError, export_fitted_gltf, gltf_provenance, load_gltf
from scenes.gltf_export import QUANTISATION_BOUND
from scenes.gltf_io import Document, read_container

pytestmark = pytest.mark.filterwarnings("ignore:has_property:DeprecationWarning")

LIN, SRGB = QUANTISATION_BOUND["linear"], QUANTISATION_BOUND["srgb"]
A, B = "shape_quad_n0_p0.bsdf.", "shape_quad2_n1_p0.bsdf."


def _strict_load(path, **options):
    """load_gltf with every warning an error: the written file must be clean, not merely loadable."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*has_property.*")
        return load_gltf(path, **options)


def _params(scene_dict):
    return mi.traverse(mi.load_dict(scene_dict))


def _value(params, key):
    value = params[key]
    return np.array(value.numpy() if hasattr(value, "numpy") else value, np.float64)


def _container(path):
    doc, blob = read_container(path)
    return Document(path, doc, blob)


def _view_bytes(document, index):
    return bytes(document.buffer_view(index, "test")[0])


# ============================================================================ the procedural model
def _orm_codes():
    """8 x 8 occlusion (R) | roughness (G) | metallic (B) codes, all three different patterns."""
    y, x = np.mgrid[0:8, 0:8]
    return np.stack([40 + 25 * x, 30 + 20 * y, (x + y) % 2 * 200 + 20], axis=-1).astype(np.uint8)


def _base_codes():
    y, x = np.mgrid[0:8, 0:8]
    return np.stack([30 * x, 30 * y, np.full((8, 8), 120), np.full((8, 8), 255)], axis=-1).astype(np.uint8)


@pytest.fixture
def two_quads(tmp_path):
    """Two quads (two meshes over the same accessors); material 0 has base colour, ORM and occlusion maps,
    material 1 shares the ORM texture. A clamping sampler and an extras block must survive the rewrite."""
    doc, blob = quad()
    doc["meshes"][0]["primitives"][0]["material"] = 0
    doc["meshes"].append({"name": "quad2", "primitives": [dict(doc["meshes"][0]["primitives"][0], material=1)]})
    doc["nodes"] = [{"mesh": 0}, {"mesh": 1, "translation": [1.2, 0, 0]}]
    doc["scenes"] = [{"nodes": [0, 1]}]
    doc["images"] = [{"uri": "base.png"}, {"uri": "orm.png"}]
    doc["samplers"] = [{"wrapS": 33071, "wrapT": 33071, "magFilter": 9729}]
    doc["textures"] = [{"source": 0, "sampler": 0}, {"source": 1, "sampler": 0}]
    doc["materials"] = [
        {"name": "painted", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                                     "baseColorFactor": [0.9, 0.8, 0.7, 1.0],
                                                     "metallicRoughnessTexture": {"index": 1},
                                                     "roughnessFactor": 0.8, "metallicFactor": 0.5},
         "occlusionTexture": {"index": 1, "strength": 0.7}, "extras": {"keep": "me"}},
        {"name": "other", "pbrMetallicRoughness": {"metallicRoughnessTexture": {"index": 1}}},
    ]
    doc["extras"] = {"author": "pbrfit tests"}
    path = write_gltf(tmp_path, doc, blob, files={"base.png": png_bytes(_base_codes()),
                                                  "orm.png": png_bytes(_orm_codes())})
    return path


def _maps(seed=0, size=8):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.05, 0.95, (size, size, 1)), rng.uniform(0.0, 1.0, (size, size, 3))


def test_provenance_names_every_material_parameter_of_the_loaded_scene(two_quads):
    provenance = gltf_provenance(two_quads)
    params = _params(load_gltf(two_quads))
    expected = {A + "roughness.data": (0, 1), A + "metallic.data": (0, 1), A + "base_color.data": (0, 0),
                B + "roughness.data": (1, 1), B + "metallic.data": (1, 1), B + "base_color.value": (1, None)}
    for key, (material, texture) in expected.items():
        assert key in params.keys(), sorted(params.keys())
        source = provenance.parameter(key)
        assert (source.material, source.texture) == (material, texture), source
    assert [s.material for s in provenance.shapes.values()] == [0, 1]
    with pytest.raises(KeyError, match="no shape"):
        provenance.parameter("shape_nope.bsdf.roughness.data")


def test_maps_round_trip_and_the_rest_is_unchanged(two_quads, tmp_path):
    rough, base = _maps()
    out = export_fitted_gltf(two_quads, tmp_path / "fit" / "fitted.glb",
                             {A + "roughness.data": rough, A + "base_color.data": base})
    before, after = _params(load_gltf(two_quads)), _params(_strict_load(out))
    # The fitted maps come back up to 8-bit quantisation.
    np.testing.assert_allclose(_value(after, A + "roughness.data"), rough, atol=LIN + 1e-6)
    np.testing.assert_allclose(_value(after, A + "base_color.data"), base, atol=SRGB + 1e-6)
    # Metallic and occlusion shared the image: they come back exactly (same codes, factor kept).
    for key in (A + "metallic.data", A + "occlusion.data", A + "occlusion_strength",
                B + "roughness.data", B + "metallic.data", B + "base_color.value"):
        np.testing.assert_array_equal(_value(after, key), _value(before, key), err_msg=key)
    src, new = _container(two_quads).json, _container(out).json
    painted = new["materials"][0]["pbrMetallicRoughness"]
    assert painted["roughnessFactor"] == 1.0 and painted["metallicFactor"] == 0.5
    assert painted["baseColorFactor"] == [1.0, 1.0, 1.0, 1.0]
    assert new["materials"][0]["extras"] == {"keep": "me"} and new["materials"][1] == src["materials"][1]
    for part in ("meshes", "nodes", "scenes", "accessors", "samplers", "extras", "asset"):
        assert new[part] == src[part], part
    # Material 1 still reads the original ORM texture, whose image bytes are untouched.
    assert new["textures"][:2] == src["textures"]
    assert new["materials"][0]["occlusionTexture"]["index"] == painted["metallicRoughnessTexture"]["index"] == 2
    old_orm = (two_quads.parent / "orm.png").read_bytes()
    document = _container(out)
    assert _view_bytes(document, new["images"][1]["bufferView"]) == old_orm
    # The mesh data: every accessor's buffer view holds the same bytes as before.
    original = _container(two_quads)
    for accessor in src["accessors"]:
        index = accessor["bufferView"]
        assert _view_bytes(document, index) == _view_bytes(original, index)


def test_the_reload_renders_like_the_scene_with_the_fitted_values_put_in(two_quads, tmp_path):
    rough, base = _maps(seed=1, size=4)  # coarser than the texture: written at its resolution, upsampled
    fitted = {A + "roughness.data": rough, A + "base_color.data": base, A + "metallic.data": 0.2}
    out = export_fitted_gltf(two_quads, tmp_path / "fitted.glb", fitted)
    options = dict(resolution=48, spp=64, view=(0.3, 0.4, 1.0))
    scene = mi.load_dict(load_gltf(two_quads, **options))
    params = mi.traverse(scene)
    params[A + "roughness.data"] = mi.TensorXf(rough.astype(np.float32))
    params[A + "base_color.data"] = mi.TensorXf(base.astype(np.float32))
    params[A + "metallic.data"] = mi.TensorXf(np.full((2, 2, 1), 0.2, np.float32))
    params.update()
    reload = mi.load_dict(_strict_load(out, **options))
    put_in, reloaded = (np.array(mi.render(s, seed=3)) for s in (scene, reload))
    other = np.array(mi.render(scene, seed=4))  # the same scene at another seed: the render noise
    noise = np.abs(put_in - other).mean()
    assert put_in.mean() > 0.05
    difference = np.abs(put_in - reloaded).mean()
    assert difference < max(0.5 * noise, 0.004), (difference, noise)
    # And a real change of the maps shows: the test can fail.
    params[A + "base_color.data"] = mi.TensorXf((base * 0.7).astype(np.float32))
    params.update()
    assert np.abs(np.array(mi.render(scene, seed=3)) - reloaded).mean() > 4 * difference


def test_constants_become_factors_without_a_texture(two_quads, tmp_path):
    out = export_fitted_gltf(two_quads, tmp_path / "c.glb", {A + "roughness.data": [0.35],
                                                            A + "metallic.data": 0.6,
                                                            A + "base_color.data": [0.2, 0.4, 0.6]})
    new = _container(out).json
    pbr = new["materials"][0]["pbrMetallicRoughness"]
    assert "metallicRoughnessTexture" not in pbr and "baseColorTexture" not in pbr
    assert pbr["roughnessFactor"] == 0.35 and pbr["metallicFactor"] == 0.6
    assert pbr["baseColorFactor"] == [0.2, 0.4, 0.6, 1.0]
    params = _params(_strict_load(out))
    assert abs(_value(params, A + "roughness.value") - 0.35) < 1e-6
    assert abs(_value(params, A + "metallic.value") - 0.6) < 1e-6
    np.testing.assert_allclose(_value(params, A + "base_color.value").ravel(), [0.2, 0.4, 0.6], atol=1e-6)
    # Occlusion still reads texture 1 (shared with material 1): nothing was copied for it.
    assert new["materials"][0]["occlusionTexture"]["index"] == 1 and new["textures"] == _container(two_quads).json["textures"]


def test_a_constant_beside_a_map_in_one_texture(two_quads, tmp_path):
    rough, _ = _maps(seed=2)
    out = export_fitted_gltf(two_quads, tmp_path / "m.glb", {A + "roughness.data": rough,
                                                            A + "metallic.data": 0.25})
    pbr = _container(out).json["materials"][0]["pbrMetallicRoughness"]
    assert pbr["metallicFactor"] == 0.25 and pbr["roughnessFactor"] == 1.0
    params = _params(_strict_load(out))
    np.testing.assert_allclose(_value(params, A + "metallic.data"), 0.25, atol=1e-6)  # B = 1 x factor
    np.testing.assert_allclose(_value(params, A + "roughness.data"), rough, atol=LIN + 1e-6)


def test_resolution_fitted_where_every_read_channel_is_fitted(two_quads, tmp_path):
    """Base colour (opaque: its alpha is not read) is written at the fitted 4 x 4; the ORM image keeps 8 x 8
    because occlusion (R) was not fitted, and keeps its codes there exactly."""
    rough, base = _maps(seed=3, size=4)
    out = export_fitted_gltf(two_quads, tmp_path / "r.glb", {A + "roughness.data": rough,
                                                            A + "base_color.data": base})
    params = _params(_strict_load(out))
    assert _value(params, A + "base_color.data").shape == (4, 4, 3)
    written = _value(params, A + "roughness.data")
    assert written.shape == (8, 8, 1)
    # Bilinear upsampling, texel centres aligned, edges clamped: fine centre i sits at coarse i / 2 - 1/4.
    at = np.clip(np.arange(8) / 2 - 0.25, 0, 3)
    rows = np.stack([np.interp(at, np.arange(4), rough[:, j, 0]) for j in range(4)], axis=1)
    expected = np.stack([np.interp(at, np.arange(4), rows[i]) for i in range(8)], axis=0)
    np.testing.assert_allclose(written[..., 0], expected, atol=LIN + 1e-5)
    before = _params(load_gltf(two_quads))
    np.testing.assert_array_equal(_value(params, A + "occlusion.data"), _value(before, A + "occlusion.data"))


def test_both_materials_fitted_get_their_own_images_and_no_orphan(two_quads, tmp_path):
    ra, _ = _maps(seed=4)
    rb, _ = _maps(seed=5)
    out = export_fitted_gltf(two_quads, tmp_path / "b.glb", {A + "roughness.data": ra,
                                                            B + "roughness.data": rb})
    params = _params(_strict_load(out))
    np.testing.assert_allclose(_value(params, A + "roughness.data"), ra, atol=LIN + 1e-6)
    np.testing.assert_allclose(_value(params, B + "roughness.data"), rb, atol=LIN + 1e-6)
    new = _container(out).json
    used_textures = {m["pbrMetallicRoughness"]["metallicRoughnessTexture"]["index"] for m in new["materials"]}
    used_images = {new["textures"][t]["source"] for t in used_textures} | {new["textures"][0]["source"]}
    assert len(used_textures) == 2 and used_images == set(range(len(new["images"]))), new


@pytest.mark.parametrize("fitted, needle", [
    ({A + "roughness.data": np.full((4, 4), np.nan)}, "NaN"),
    ({A + "roughness.data": np.full((4, 4), 1.5)}, "must lie in [0, 1]"),
    ({A + "base_color.data": np.zeros((4, 4, 2))}, "3 channel"),
    ({"shape_nope.bsdf.roughness.data": 0.5}, "no shape 'shape_nope'"),
    ({A + "opacity.data": 0.5}, "'opacity' has no glTF material slot"),
    ({"shape_quad_n0_p0.emitter.radiance.value": 0.5}, "emission"),
    ({B + "base_color.value": np.zeros((4, 4, 3))}, "no baseColorTexture"),
])
def test_mistakes_are_refused_before_anything_is_written(two_quads, tmp_path, fitted, needle):
    out = tmp_path / "x.glb"
    with pytest.raises(AssetError) as info:
        export_fitted_gltf(two_quads, out, fitted)
    assert needle in str(info.value) and "\n" not in str(info.value)
    assert not out.exists() and not list(tmp_path.glob("x.glb*"))


def test_the_output_must_be_a_glb(two_quads, tmp_path):
    with pytest.raises(AssetError, match="must end in .glb"):
        export_fitted_gltf(two_quads, tmp_path / "x.gltf", {})


# ============================================================================ WaterBottle
def test_water_bottle_round_trip(shared_asset, tmp_path):
    source = shared_asset("models", "WaterBottle", "WaterBottle.gltf")
    key = "shape_WaterBottle_n0_p0.bsdf.bsdf."
    rng = np.random.default_rng(7)
    # Smooth maps at a fit's resolution (64^2), as a fit returns them.
    y, x = np.mgrid[0:64, 0:64] / 63.0
    rough = (0.3 + 0.4 * x * y)[..., None]
    metal = (0.1 + 0.8 * (x > 0.5))[..., None]
    base = np.clip(np.stack([x, y, 1 - x], axis=-1) * 0.8 + 0.1 + rng.normal(0, 0.01, (64, 64, 3)), 0, 1)
    fitted = {key + "roughness.data": rough, key + "metallic.data": metal, key + "base_color.data": base}
    options = dict(normalize=True, resolution=40, spp=32)
    out = export_fitted_gltf(source, tmp_path / "fitted.glb", fitted, options)
    reload = mi.load_dict(_strict_load(out, **options))
    params = mi.traverse(reload)
    # Base colour: every channel it reads was fitted, so it is written at 64^2; quantisation only.
    np.testing.assert_allclose(_value(params, key + "base_color.data"), base, atol=SRGB + 1e-6)
    # Roughness and metallic share the image with the occlusion (R, not fitted): 2048^2, upsampled.
    written = _value(params, key + "roughness.data")
    assert written.shape == (2048, 2048, 1)
    np.testing.assert_allclose(written.reshape(64, 32, 64, 32).mean(axis=(1, 3)), rough[..., 0], atol=0.01)
    scene = mi.load_dict(load_gltf(source, **options))
    before = mi.traverse(scene)
    for unchanged in (key + "occlusion.data", "shape_WaterBottle_n0_p0.bsdf.normals.data"):
        np.testing.assert_array_equal(_value(params, unchanged), _value(before, unchanged), err_msg=unchanged)
    # The mesh buffers are the same bytes as in WaterBottle.bin.
    original, document = _container(source), _container(out)
    src = original.json
    for accessor in src["accessors"]:
        view = accessor["bufferView"]
        assert _view_bytes(document, view) == _view_bytes(original, view)
    for part in ("meshes", "nodes", "accessors", "scenes"):
        assert document.json[part] == src[part], part
    # It renders as the scene with the fitted values put in (same seed: only the texels differ).
    for k, v in fitted.items():
        before[k] = mi.TensorXf(v.astype(np.float32))
    before.update()
    put_in = np.array(mi.render(scene, seed=5))
    noise = np.abs(put_in - np.array(mi.render(scene, seed=6))).mean()
    difference = np.abs(put_in - np.array(mi.render(reload, seed=5))).mean()
    assert difference < 0.5 * noise, (difference, noise)
