"""A plugin declares what is fittable, and the fitter takes it from there: a toy plugin, fitted untouched."""
import numpy as np
import pytest

import materials  # noqa: F401
import drjit as dr
import mitsuba as mi

from materials.fittable import Fittable
from fitting import config_from_dict, fit


class ToyGain(mi.BSDF):
    """A grey diffuse BSDF whose albedo is ``gain / 4``, with ``gain`` in [0, 4]: a range no default guesses."""

    FITTABLE = {"gain": Fittable(0.0, 4.0)}

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        self.gain = mi.Float(props.get("gain", 1.0))
        self.m_components = [mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide]
        self.m_flags = self.m_components[0]

    def _albedo(self):
        return mi.Color3f(self.gain / 4.0)

    def sample(self, ctx, si, sample1, sample2, active=True):
        bs = mi.BSDFSample3f()
        bs.wo = mi.warp.square_to_cosine_hemisphere(sample2)
        bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(bs.wo)
        bs.eta = 1.0
        bs.sampled_type = mi.UInt32(+mi.BSDFFlags.DiffuseReflection)
        bs.sampled_component = 0
        ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(bs.wo) > 0)
        return bs, dr.select(ok, self._albedo(), 0.0)

    def eval(self, ctx, si, wo, active=True):
        ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0)
        return dr.select(ok, self._albedo() * dr.inv_pi * mi.Frame3f.cos_theta(wo), 0.0)

    def pdf(self, ctx, si, wo, active=True):
        ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0)
        return dr.select(ok, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

    def traverse(self, callback):
        callback.put("gain", self.gain, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        pass

    def to_string(self):
        return "ToyGain[]"


mi.register_bsdf("toy_gain_for_tests", lambda props: ToyGain(props))


def toy_config(iterations=40, **fit_options):
    fit_table = {"params": ["gain"], "iterations": iterations, "spp": 4, "views_per_step": 2, "progress": False,
                 "seed": 2}
    fit_table.update(fit_options)
    return config_from_dict({
        "scene": {"scene_dict": {"ball": {"type": "sphere", "bsdf": {"type": "toy_gain_for_tests", "gain": 3.0}}},
                  "environment": "sky", "max_depth": 2},
        "target": {"views": 3, "resolution": 16, "spp": 32, "held_out": 0},
        "fit": fit_table})


def test_a_new_plugin_is_fitted_in_its_declared_range():
    result = fit(toy_config())
    p = result.report["params"]["gain"]
    assert p["range"] == [0.0, 4.0], "the range comes from the plugin's FITTABLE table"
    value = float(result.maps["gain"].ravel()[0])
    assert result.status == "completed" and abs(value - 3.0) < 0.1, f"fitted gain {value:.3f}, truth 3.0"
    assert p["rmse_initial"] == pytest.approx(1.0, abs=1e-3), "the start is the middle of the declared range"


def test_undeclared_parameters_are_not_offered():
    from fitting import ConfigError

    with pytest.raises(ConfigError, match=r"no fittable parameter 'to_world'; it has: gain"):
        fit(toy_config(params=["to_world"]))


def test_ranges_may_narrow_a_declared_range_but_not_leave_it():
    from fitting import ConfigError

    with pytest.raises(ConfigError, match=r"fit.ranges.gain = \[0, 5\] leaves the parameter's physical range \[0, 4\]"):
        fit(toy_config(ranges={"gain": [0, 5]}))
    with pytest.raises(ConfigError, match=r"fit.init.gain = 4.5 lies outside its range \[0, 4\]"):
        fit(toy_config(init={"gain": 4.5}))
