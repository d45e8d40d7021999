"""Losses (Dr.Jit) and regularisers (numpy): values and gradients."""
import numpy as np
import pytest

import materials  # noqa: F401
import drjit as dr
import mitsuba as mi

from fitting import losses


@pytest.mark.parametrize("name", ["l2", "l1", "relative", "tonemapped"])
def test_loss_zero_on_equal_images_and_positive_otherwise(name, rng):
    target = rng.uniform(size=(6, 5, 3)).astype(np.float32)
    fn = losses.get(name)
    same = fn(mi.TensorXf(target), mi.TensorXf(target))
    other = fn(mi.TensorXf(target + 0.1), mi.TensorXf(target))
    assert float(same.numpy().ravel()[0]) == 0.0
    assert float(other.numpy().ravel()[0]) > 0.0


def test_l2_value_and_gradient(rng):
    x = rng.uniform(size=(4, 4, 3)).astype(np.float32)
    y = rng.uniform(size=(4, 4, 3)).astype(np.float32)
    image = mi.TensorXf(x)
    dr.enable_grad(image)
    loss = losses.l2(image, mi.TensorXf(y))
    dr.backward(loss)
    assert np.isclose(float(loss.numpy().ravel()[0]), np.mean((x - y) ** 2), rtol=1e-5)
    assert np.allclose(dr.grad(image).numpy(), 2 * (x - y) / x.size, rtol=1e-4, atol=1e-8)


def test_unknown_loss_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown loss 'l3'"):
        losses.get("l3")
