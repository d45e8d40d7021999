"""Fuzzing the fit config and cameras.json: every mutation ends in a fit or in one line naming the mistake.

From a valid tiny fit (the demo's sphere with its roughness map, 8² views, 2 steps), every key of
[scene], [target] and [fit] and every field of a cameras.json is set to each of a list of bad and
odd values (NaN, infinities, huge numbers, empty and wrong-shaped lists, booleans for numbers,
strings, tables, None). Each case must end in one of:

- a ``ConfigError``, ``AssetError`` or ``FitError`` whose message is one line;
- a finished fit whose ``report.json`` parses with Python's strict JSON reader (no NaN or
  Infinity), status "completed" or "diverged" (the guards' stop), or "interrupted" where the value
  is a budget too long to run here (the test stops every fit after a few steps, as Ctrl-C would).

Most mutations are refused by validation alone; a mutation that validation accepts runs the tiny
fit, once per distinct config (a cache), so the whole file stays within about a minute.
"""
import copy
import json
import math
from dataclasses import fields

import numpy as np
import pytest

import materials  # noqa: F401
import mitsuba as mi

from fitting import ConfigError, FitError, config_from_dict, fit, optimize
from fitting.config import FitSettings, SceneConfig, TargetConfig, to_dict
from fitting.demo_fit import demo_scene
from fitting.views import load_targets
from scenes import AssetError
from scenes.images import write_image

NAN, INF = float("nan"), float("inf")
#: The values every key and field is set to (None: a Python caller's "absent").
VALUES = [NAN, INF, -INF, 0, 1, -1, 0.5, 1e300, 10 ** 12, "", "text", [], [1], [1, 2], [1, 2, 3], [NAN] * 3,
          [[1]], {}, {"a": 1}, True, False, None]
#: For cameras.json fields, also: the field left out.
DELETE = "<deleted>"
#: Steps after which every fit is stopped as if interrupted (a budget of 10**12 steps must end too).
STOP_AFTER = 4
#: Loop bugs found by this fuzz (valid configs, so not the config's to refuse): case id -> the bug.
#: Known loop bugs by case id, marked xfail(strict): none left (the report writes an infinite PSNR as null).
LOOP_BUGS = {}


def base_config() -> dict:
    return {"scene": {"scene_dict": demo_scene, "environment": "sky", "max_depth": 2},
            "target": {"views": 1, "held_out": 1, "resolution": 8, "spp": 4, "elevation": [0, 30]},
            "fit": {"params": ["roughness"], "iterations": 2, "spp": 1, "progress": False,
                    "start_resolution": 2, "max_resolution": 4, "checkpoint_every": 1000}}


def case_id(where: str, value) -> str:
    text = "deleted" if value is DELETE else json.dumps(value) if not isinstance(value, float) else repr(value)
    return f"{where}={text}"


def marked(cases):
    """pytest params, the known loop bugs marked xfail(strict) with their one-line reason."""
    out = []
    for where, value in cases:
        cid = case_id(where, value)
        marks = [pytest.mark.xfail(strict=True, reason=LOOP_BUGS[cid])] if cid in LOOP_BUGS else []
        out.append(pytest.param(where, value, id=cid, marks=marks))
    return out


def assert_one_line(error):
    message = str(error)
    assert message.strip() and "\n" not in message, f"{type(error).__name__} over several lines: {message!r}"
    assert "Traceback" not in message


def strict_json(text: str):
    def refuse(name):
        raise AssertionError(f"the report holds {name}, which strict JSON has no number for")
    return json.loads(text, parse_constant=refuse)


_RUNS = {}


def checked_chart(path, history, level_changes=(), title=""):
    """Stands in for ``optimize.loss_chart`` (matplotlib's layout costs 0.9 s a fit, most of a tiny fit's
    time): it checks the data the chart would draw, which is what a mutation could break."""
    assert all(math.isfinite(h["loss"]) for h in history), "a non-finite loss in the history"
    path.parent.mkdir(parents=True, exist_ok=True)


def run_once(config, key: str, out_dir):
    """The outcome of fitting ``config`` ("refused: ..." or the report), cached by ``key``."""
    if key not in _RUNS:
        try:
            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(optimize, "loss_chart", checked_chart)
                result = fit(config, out_dir, stop_after=STOP_AFTER)
        except (ConfigError, AssetError, FitError) as error:
            assert_one_line(error)
            _RUNS[key] = ("error", str(error))
        else:
            report = strict_json((out_dir / "report.json").read_text())
            assert result.status in ("completed", "diverged", "interrupted"), result.status
            assert result.status != "interrupted" or report["iterations"] == STOP_AFTER
            assert all(np.all(np.isfinite(m)) for m in result.maps.values()), "a fitted map holds NaN"
            _RUNS[key] = ("fit", result.status)
    return _RUNS[key]


def config_key(config) -> str:
    data = to_dict(config)
    data["target"]["cameras_text"] = (config.resolve_path(config.target.cameras).read_text()
                                      if config.target.cameras else None)
    return json.dumps(data, sort_keys=True, default=repr)


# ---------------------------------------------------------------- the config's keys
CONFIG_CASES = [(f"{table}.{f.name}", value)
                for table, cls in (("scene", SceneConfig), ("target", TargetConfig), ("fit", FitSettings))
                for f in fields(cls) if f.name != "scene_dict" for value in VALUES]


@pytest.mark.parametrize("where,value", marked(CONFIG_CASES))
def test_a_mutated_config_fits_or_is_refused_in_one_line(where, value, tmp_path):
    table, key = where.split(".")
    data = base_config()
    data[table][key] = copy.deepcopy(value)
    try:
        config = config_from_dict(data)
    except ConfigError as error:
        assert_one_line(error)
        assert where in str(error) or f"[{table}]" in str(error), f"the message names another key: {error}"
        return
    run_once(config, config_key(config), tmp_path / "out")


# ---------------------------------------------------------------- cameras.json's fields
def look_at(origin):
    return np.asarray(mi.ScalarTransform4f().look_at(origin=origin, target=[0, 0, 0], up=[0, 1, 0]).matrix).tolist()


def base_cameras() -> dict:
    return {"fov": 35,
            "views": [{"image": "v0.exr", "to_world": look_at([0, 1, 4])},
                      {"image": "v1.exr", "origin": [4, 1, 0], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 30},
                      {"image": "v2.exr", "origin": [-3, 2, 3], "target": [0, 0, 0]}],
            "held_out": ["v2.exr"]}


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Three tiny EXR targets: the demo sphere's colour on a sky-like grey."""
    folder = tmp_path_factory.mktemp("photos")
    for i in range(3):
        image = np.full((8, 8, 3), 0.3, np.float32)
        image[2:6, 2:6] = [0.8, 0.6, 0.3]
        write_image(folder / f"v{i}.exr", image)
    return folder


CAMERA_FIELDS = ([f"cameras.{k}" for k in ("fov", "views", "held_out")]
                 + [f"views[0].{k}" for k in ("image", "to_world", "fov", "origin")]
                 + [f"views[1].{k}" for k in ("image", "origin", "target", "up", "fov", "to_world")])
CAMERA_CASES = [(where, value) for where in CAMERA_FIELDS for value in VALUES + [DELETE]]


def mutated_cameras(where: str, value) -> dict:
    cameras = base_cameras()
    owner, key = where.split(".")
    table = cameras if owner == "cameras" else cameras["views"][int(owner[6])]
    if value is DELETE:
        table.pop(key, None)
    else:
        table[key] = copy.deepcopy(value)
    return cameras


@pytest.mark.parametrize("where,value", marked(CAMERA_CASES))
def test_a_mutated_cameras_file_fits_or_is_refused_in_one_line(where, value, photos, tmp_path):
    cameras_path = tmp_path / "cameras.json"
    cameras_path.write_text(json.dumps(mutated_cameras(where, value)))
    data = base_config()
    data["target"] = {"synthetic": False, "images": str(photos), "cameras": str(cameras_path)}
    config = config_from_dict(data)
    try:
        load_targets(config)
    except AssetError as error:
        assert_one_line(error)
        assert str(error).startswith((str(cameras_path), str(photos))), f"the message names no file: {error}"
        return
    run_once(config, config_key(config), tmp_path / "out")


def test_the_fuzz_covers_every_key():
    """A key added to the config is fuzzed without editing this file; the value list has each kind."""
    keys = {where for where, _ in CONFIG_CASES}
    assert "fit.lr" in keys and "target.up" in keys and "scene.environment_scale" in keys
    kinds = {type(v).__name__ for v in VALUES}
    assert {"float", "int", "str", "list", "dict", "bool", "NoneType"} <= kinds
    assert any(isinstance(v, float) and math.isnan(v) for v in VALUES) and 1e300 in VALUES
