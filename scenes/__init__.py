"""pbrfit's scene builders: the course's scenes as presets, glTF models, images.

Every builder returns a Mitsuba scene dict (``mi.load_dict`` takes it); no
rendering happens here.
"""
import materials  # noqa: F401  (sets up Dr.Jit and registers the plugins first)

from .assets import asset, assets_dir
from .errors import AssetError
from .presets import PRESETS, preset, preset_names


def load_gltf(path, **options) -> dict:
    """A glTF 2.0 / GLB file as a Mitsuba scene dict (see ``scenes.gltf.load_gltf``)."""
    from .gltf import load_gltf as _load_gltf

    return _load_gltf(path, **options)


def gltf_provenance(path, **options):
    """Which glTF node, mesh, primitive and material made each shape and parameter (``scenes.gltf.gltf_provenance``)."""
    from .gltf import gltf_provenance as _gltf_provenance

    return _gltf_provenance(path, **options)


def export_fitted_gltf(source, out, fitted, options=None):
    """The model with fitted material values written in, as a ``.glb`` (``scenes.gltf_export``)."""
    from .gltf_export import export_fitted_gltf as _export

    return _export(source, out, fitted, options)


__all__ = ["AssetError", "PRESETS", "asset", "assets_dir", "export_fitted_gltf", "gltf_provenance", "load_gltf",
           "preset", "preset_names"]
