"""A height or normal map holding NaN is refused when the plugin loads (it would render black pixels)."""
import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

from scenes.images import bitmap_texture


@pytest.mark.parametrize("plugin,name,channels", [("bump", "height", 1), ("normal_map", "normals", 3)])
def test_a_map_with_nan_texels_is_refused(plugin, name, channels):
    data = np.full((4, 4, channels), 0.5, np.float32)
    data[1, 2, 0] = np.nan
    with pytest.raises(Exception, match=rf"{plugin}: `{name}` texture holds non-finite values"):
        mi.load_dict({"type": plugin, name: bitmap_texture(data, "linear", channels), "bsdf": {"type": "diffuse"}})
    data[1, 2, 0] = 0.5
    mi.load_dict({"type": plugin, name: bitmap_texture(data, "linear", channels), "bsdf": {"type": "diffuse"}})
