"""Image I/O and colour handling, re-exported from ``materials.image_io`` where they live.

The plugins read image files too (the ``cubemap`` emitter its faces), and a plugin never
imports a scene builder, so the reader sits in the lowest layer; this module keeps the
names where scene code and users have always imported them.
"""
from materials.image_io import (COLOR_SPACES, MAX_IMAGE_PIXELS, as_image, bitmap_texture, check_image_size,
                                image_from_bytes, linear_to_srgb, max_image_pixels, read_image, srgb_to_linear,
                                write_data_png, write_image)

__all__ = ["COLOR_SPACES", "MAX_IMAGE_PIXELS", "as_image", "bitmap_texture", "check_image_size", "image_from_bytes",
           "linear_to_srgb", "max_image_pixels", "read_image", "srgb_to_linear", "write_data_png", "write_image"]
