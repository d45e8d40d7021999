"""``AssetError``, re-exported from ``materials.errors`` where it is defined (the plugins raise it too)."""
from materials.errors import AssetError

__all__ = ["AssetError"]
