"""Denoising for display: closer to a converged render than the noisy one, the same brightness, one line when absent."""
import sys

import numpy as np
import pytest

import materials  # noqa: F401
import scenes
from fitting.cli import main
from fitting.render import DenoiseError, denoise, render, render_denoised
from scenes.images import read_image


@pytest.fixture(scope="module")
def spheres():
    """Two by two glTF-PBR spheres under the procedural sky and sun, 48 x 48: the gallery's grain in small."""
    scene = scenes.preset("pbr_spheres", size=(48, 48), spp=8, count=2)
    reference = render(scene, spp=1024, seed=100, progress=False)
    return scene, reference


def _display_rmse(image, reference):
    """RMSE of what a PNG shows (clipped to [0, 1]): the sun's direct reflections saturate either way."""
    return float(np.sqrt(np.mean((np.clip(image, 0, 1) - np.clip(reference, 0, 1)) ** 2)))


def test_denoising_brings_a_noisy_render_closer_to_the_reference(spheres):
    scene, reference = spheres
    noisy = render(scene, spp=8, seed=1, progress=False)
    clean = render_denoised(scene, spp=8, seed=1, progress=False)
    before, after = _display_rmse(noisy, reference), _display_rmse(clean, reference)
    # Measured here: 0.081 -> 0.044 (a second 1024-spp reference differs from this one by 0.028).
    assert after < 0.7 * before, (before, after)
    # Brightness is kept: the mean moves by under 2 % (the noisy render's own mean is the one kept).
    assert abs(clean.mean() - noisy.mean()) < 0.02 * noisy.mean(), (clean.mean(), noisy.mean())
    assert abs(np.clip(clean, 0, 1).mean() - np.clip(reference, 0, 1).mean()) < 0.02 * reference.mean()


def test_alpha_is_kept_and_shapes_checked():
    image = np.random.default_rng(0).uniform(0, 1, (16, 16, 4)).astype(np.float32)
    out = denoise(image)
    assert out.shape == image.shape and np.array_equal(out[..., 3], image[..., 3])
    assert np.all(np.isfinite(out)) and out[..., :3].std() < image[..., :3].std()  # white noise is smoothed


def test_render_denoise_writes_a_file(tmp_path, capsys):
    out = tmp_path / "spheres.png"
    assert main(["render", "pbr_spheres", "--size", "32x32", "--spp", "4", "--denoise", "--out", str(out)]) == 0
    assert read_image(out).shape == (32, 32, 3)


@pytest.mark.parametrize("breakage, needle", [("missing", "not available"), ("broken", "failed (RuntimeError")])
def test_a_missing_or_broken_denoiser_is_one_line(tmp_path, capsys, monkeypatch, breakage, needle):
    if breakage == "missing":
        monkeypatch.setitem(sys.modules, "pyoidn", None)  # what `import pyoidn` meets when it is not installed
    else:
        import pyoidn

        def fail(*args, **kwargs):
            raise RuntimeError("OIDN: unsupported CPU")

        monkeypatch.setattr(pyoidn, "denoise", fail)
    out = tmp_path / "x.png"
    code = main(["render", "pbr_spheres", "--size", "16x16", "--spp", "2", "--denoise", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("pbrfit: error: denoise: "), err
    assert needle in err[0] and not out.exists()
    with pytest.raises(DenoiseError):
        denoise(np.zeros((4, 4, 3), np.float32))
