"""Config files: a valid TOML loads with its defaults; every mistake is one clear line naming file and key."""
import ast
from dataclasses import MISSING, fields
from pathlib import Path

import pytest

import materials  # noqa: F401
from fitting import ConfigError, load_config
from fitting.cli import run_fit_command
from fitting.config import tomllib

ROOT = Path(__file__).resolve().parents[2]
#: Names that, joined by |, make a type union (Python 3.10) rather than a bitwise or.
TYPE_NAMES = {"int", "float", "str", "bool", "bytes", "list", "dict", "tuple", "set", "object", "type", "Path"}

GOOD = """
[scene]
preset = "pbr_spheres"
environment = "sky"

[target]
views = 6
resolution = 64

[fit]
params = ["roughness"]
iterations = 50

[fit.init]
roughness = 0.4
"""


def write(tmp_path, text, name="fit.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_good_config_loads_with_defaults(tmp_path):
    config = load_config(write(tmp_path, GOOD))
    assert config.scene.preset == "pbr_spheres"
    assert config.target.resolution == [64, 64]
    assert config.fit.iterations == 50 and config.fit.init == {"roughness": 0.4}
    assert config.fit.loss == "l2" and config.fit.mapping == "auto"
    assert config.base_dir == tmp_path.resolve()


@pytest.mark.parametrize("change,message", [
    (("iterations = 50", "iteration = 50"), r"\[fit\] has no key 'iteration' \(did you mean 'iterations'\?\)"),
    (("iterations = 50", "iterations = -3"), r"fit.iterations must be a positive integer, got -3"),
    (('params = ["roughness"]', "params = []"), r"fit.params must be a non-empty list"),
    (('preset = "pbr_spheres"', 'preset = "pbr_spheres"\ngltf = "a.glb"'), r"exactly one of 'gltf'"),
    (("resolution = 64", "resolution = 3"), r"target.resolution must be an integer >= 8"),
    (("roughness = 0.4", 'roughness = "high"'), r"fit.init.roughness must be a number"),
    (("iterations = 50", 'iterations = 50\nloss = "l3"'), r"fit.loss must be one of l2, l1, relative, tonemapped"),
    (("[target]", "[targets]"), r"unknown table \[targets\] \(did you mean 'target'\?\)"),
])
def test_config_errors_are_clear(tmp_path, change, message):
    path = write(tmp_path, GOOD.replace(*change))
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(info.value).startswith(str(path)), "the message must name the file first"
    assert "\n" not in str(info.value)


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(write(tmp_path, "[scene\npreset = 1"))
    with pytest.raises(ConfigError, match="cannot read the config"):
        load_config(tmp_path / "absent.toml")


def test_command_prints_one_line_for_user_errors(tmp_path, capsys):
    code = run_fit_command(write(tmp_path, GOOD.replace("iterations = 50", "iterations = 0")), tmp_path / "out")
    out = capsys.readouterr().err.strip()
    assert code == 2
    assert out.startswith("pbrfit: error: ") and "fit.iterations" in out and "\n" not in out


def test_example_configs_load():
    from pathlib import Path

    examples = sorted((Path(__file__).resolve().parents[2] / "examples").glob("*.toml"))
    assert examples, "examples/*.toml missing"
    for path in examples:
        config = load_config(path)
        assert config.fit.params, path


def test_constant_rate_must_be_positive():
    from fitting.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match="fit.constant_lr must be a positive number, got -1"):
        config_from_dict({"scene": {"preset": "pbr_spheres"}, "fit": {"params": ["metallic"], "constant_lr": -1}})


def test_a_broken_asset_in_the_scene_is_named_by_the_command(tmp_path, capsys):
    """A cube-map folder without its faces: the plugin's AssetError reaches the user as one line naming it."""
    (tmp_path / "sky_faces").mkdir()
    config = write(tmp_path, GOOD.replace('environment = "sky"', 'environment = "sky_faces"'))
    code = run_fit_command(config, tmp_path / "out")
    out = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in out
    assert out.startswith("pbrfit: error: ") and "sky_faces" in out and "Traceback" not in out


# ---------------------------------------------------------------- removed options
@pytest.mark.parametrize("name,value", [("batch_views", "true"), ("ladder_split", '"texels"'),
                                        ("regularizer", '"tv"'), ("reg_weight", "0.002"), ("smoothing", "1.0"),
                                        ("adam_normalise", '"map"'), ("select", '"held_out"'),
                                        ("select_every", "25"), ("optimizer", '"adam"')])
def test_a_removed_option_is_refused_with_what_measured_against_it(tmp_path, name, value):
    from fitting.config import REMOVED, FitSettings

    path = write(tmp_path, GOOD.replace("iterations = 50", f"iterations = 50\n{name} = {value}"))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: fit.{name} was removed: ") and "\n" not in message
    assert REMOVED[name] in message, "the message says what measured against the option"
    assert name not in {f.name for f in fields(FitSettings)}, "a removed option is no field of FitSettings"


def test_the_report_no_longer_carries_removed_options(tmp_path):
    from fitting.config import REMOVED, to_dict

    settings = to_dict(load_config(write(tmp_path, GOOD)))["fit"]
    assert not set(REMOVED) & set(settings)


# ---------------------------------------------------------------- the docs' table is the code's
def documented_keys():
    """{(table, key): default cell} from the table in docs/fitting.md, section "The config (TOML)"."""
    text = (ROOT / "docs" / "fitting.md").read_text()
    section = text.split("## The config (TOML)", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or not cells[0].startswith("`["):
            continue
        table, key, default = cells[0].strip("`[]"), cells[1].strip("`"), cells[2]
        assert (table, key) not in rows, f"{table}.{key} is documented twice"
        rows[(table, key)] = default
    return rows


def dataclass_defaults():
    from fitting.config import FitSettings, SceneConfig, TargetConfig

    out = {}
    for table, cls in (("scene", SceneConfig), ("target", TargetConfig), ("fit", FitSettings)):
        for f in fields(cls):
            out[(table, f.name)] = f.default_factory() if f.default_factory is not MISSING else f.default
    return out


def test_every_config_field_is_documented_and_nothing_else():
    documented, code = set(documented_keys()), set(dataclass_defaults())
    assert documented, "the config table in docs/fitting.md was not found"
    assert not code - documented, f"fields missing from docs/fitting.md: {sorted(code - documented)}"
    assert not documented - code, f"documented keys the code does not have: {sorted(documented - code)}"


def test_every_documented_default_is_the_code_default():
    code = dataclass_defaults()
    for (table, key), cell in documented_keys().items():
        default = code[(table, key)]
        if cell == "*unset*":
            assert default is None, f"{table}.{key}: documented unset, the code's default is {default!r}"
        elif cell == "*required*":
            assert not default, f"{table}.{key}: documented required, the code has default {default!r}"
        else:
            assert cell.startswith("`") and cell.endswith("`"), f"{table}.{key}: default cell {cell!r}"
            value = tomllib.loads(f"v = {cell.strip('`')}")["v"]
            assert value == default and type(value) is type(default), \
                f"{table}.{key}: documented {cell}, the code's default is {default!r}"


def test_a_required_key_is_refused_when_absent():
    from fitting.config import config_from_dict

    with pytest.raises(ConfigError, match="fit.params must be a non-empty list"):
        config_from_dict({"scene": {"preset": "pbr_spheres"}, "fit": {}})


# ---------------------------------------------------------------- the Python the code needs
def python_floor():
    text = (ROOT / "pyproject.toml").read_text()
    spec = tomllib.loads(text)["project"]["requires-python"]
    assert spec.startswith(">="), spec
    return tuple(int(x) for x in spec[2:].split("."))[:2]


def sources():
    for folder in ("materials", "scenes", "fitting", "benchmarks", "tests"):
        yield from sorted((ROOT / folder).rglob("*.py"))


def test_the_sources_parse_as_the_oldest_python_the_project_accepts():
    """requires-python in pyproject.toml: no newer syntax (match, except*, ...) anywhere in the code."""
    floor = python_floor()
    for path in sources():
        ast.parse(path.read_text(), str(path), feature_version=floor)


def test_no_newer_type_syntax_is_evaluated_at_runtime():
    """``int | None`` runs only on Python >= 3.10; below that it must stay an unevaluated annotation."""
    if python_floor() >= (3, 10):
        pytest.skip("requires-python admits | between types")
    for path in sources():
        tree = ast.parse(path.read_text())
        lazy = any(isinstance(n, ast.ImportFrom) and n.module == "__future__"
                   and any(a.name == "annotations" for a in n.names) for n in tree.body)
        annotations = []
        for node in ast.walk(tree):
            if isinstance(node, ast.AnnAssign):
                annotations.append(node.annotation)
            elif isinstance(node, ast.arg) and node.annotation is not None:
                annotations.append(node.annotation)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.returns is not None:
                annotations.append(node.returns)
        inside = {id(n) for a in annotations for n in ast.walk(a)} if lazy else set()
        for node in ast.walk(tree):
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr) and id(node) not in inside:
                operands = (node.left, node.right)
                assert not any(isinstance(o, ast.Constant) and o.value is None
                               or isinstance(o, ast.Name) and o.id in TYPE_NAMES for o in operands), \
                    f"{path}:{node.lineno}: a type union evaluated at runtime needs Python 3.10"


def test_toml_is_read_without_tomllib_below_python_3_11():
    """tomllib is 3.11's; below, the config reader falls back to tomli, which pyproject.toml installs."""
    text = (ROOT / "fitting" / "config.py").read_text()
    assert "except ModuleNotFoundError" in text and "import tomli as tomllib" in text
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    if python_floor() < (3, 11):
        assert any(d.replace(" ", "").startswith("tomli>=") and "python_version<'3.11'" in d.replace(" ", "")
                   for d in dependencies), dependencies


# ---------------------------------------------------------------- bad values, one line each
def with_line(table: str, line: str) -> str:
    """GOOD, its [fit.init] written inline, with ``line`` (one or more lines) in ``[table]``; the keys
    it sets replace GOOD's (a TOML key set twice is a parse error)."""
    base = GOOD.replace("\n[fit.init]\nroughness = 0.4\n", "").replace("[fit]\n", "[fit]\ninit = {roughness = 0.4}\n")
    keys = {ln.split("=", 1)[0].strip() for ln in line.splitlines()}
    kept = [ln for ln in base.splitlines() if ln.split("=", 1)[0].strip() not in keys]
    return "\n".join(kept).replace(f"[{table}]\n", f"[{table}]\n{line}\n", 1) + "\n"


# Every case was reproduced on the loop before these checks: it completed, ran silently for
# seconds, ran out of memory, or raised an exception that was not the config's.
BAD_VALUES = [
    # Non-finite numbers, anywhere (nested tables and lists included).
    ("fit", "lr = nan", r"fit.lr must be a finite number, got nan"),
    ("fit", "lr = inf", r"fit.lr must be a finite number, got inf"),
    ("fit", "init = {x = nan}", r"fit.init.x must be a finite number, got nan"),
    ("fit", "init = {base_color = [0.5, -inf, 0.5]}", r"fit.init.base_color\[1\] must be a finite number"),
    ("fit", "ranges = {roughness = [0, nan]}", r"fit.ranges.roughness\[1\] must be a finite number"),
    ("scene", "options = {size = [64, nan]}", r"scene.options.size\[1\] must be a finite number"),
    ("scene", 'lights = [{type = "point", position = [0, 3, 3], intensity = inf}]',
     r"scene.lights\[0\].intensity must be a finite number, got inf"),
    ("target", "up = [0, nan, 0]", r"target.up\[1\] must be a finite number"),
    ("target", "fov = nan", r"target.fov must be a finite number"),
    ("fit", "seconds = nan", r"fit.seconds must be a finite number, got nan"),
    # Booleans are never numbers.
    ("fit", "seconds = true", r"fit.seconds must be a positive number of seconds, got true"),
    ("fit", "lr = true", r"fit.lr must be a positive number, got true"),
    ("target", "views = true", r"target.views must be an integer in \[1, 256\], got true"),
    ("target", "resolution = [true, 64]", r"target.resolution must be an integer >= 8"),
    ("target", "up = [0, true, 0]", r"target.up must be a non-zero vector"),
    ("fit", "init = {roughness = true}", r"fit.init.roughness must be a number, a list of 1 or 3 numbers"),
    ("fit", "ranges = {roughness = [false, true]}", r"fit.ranges.roughness must be \[lo, hi\]"),
    ("scene", 'lights = [{type = "point", position = [0, 3, 3], intensity = true}]',
     r"scene.lights\[0\].intensity must be a number >= 0 or an RGB list of 3, got true"),
    # init: empty lists, wrong shapes, strings other than "truth", values outside a given range.
    ("fit", "init = {metalness = []}", r"fit.init.metalness must be a number, a list of 1 or 3 numbers"),
    ("fit", "init = {metalness = [0.1, 0.2]}", r"fit.init.metalness must be a number, a list of 1 or 3"),
    ("fit", "init = {metalness = [[0.5]]}", r"fit.init.metalness must be a number, a list of 1 or 3"),
    ("fit", 'init = {metalness = "truht"}', r"fit.init.metalness .*got 'truht' \(did you mean 'truth'\?\)"),
    ("fit", 'init = {roughness = 5}\nranges = {roughness = [0, 1]}',
     r"fit.init.roughness = 5 lies outside fit.ranges.roughness = \[0.0, 1.0\]"),
    # ranges: names no fitted parameter, lo >= hi, wrong shape.
    ("fit", "ranges = {shininess = [1, 500]}", r"fit.ranges.shininess: no parameter in fit.params is 'shininess'"),
    ("fit", "ranges = {roughness = [1, 1]}", r"fit.ranges.roughness must be \[lo, hi\], two numbers with lo < hi"),
    ("fit", "ranges = {roughness = [0.9, 0.1]}", r"fit.ranges.roughness must be \[lo, hi\]"),
    ("fit", "ranges = {roughness = [0, 1, 2]}", r"fit.ranges.roughness must be \[lo, hi\]"),
    ("fit", "ranges = {roughness = 1}", r"fit.ranges.roughness must be \[lo, hi\]"),
    # Camera placement and light.
    ("target", "up = [0, 0, 0]", r"target.up must be a non-zero vector \[x, y, z\], got \[0, 0, 0\]"),
    ("target", "distance = -2", r"target.distance must be a distance in bounding radii in \(0, 1000\]"),
    ("target", "distance = 0", r"target.distance must be a distance in bounding radii .* got 0"),
    ("scene", "environment_scale = -1", r"scene.environment_scale must be a number in \(0, 1e\+06\], got -1"),
    ("target", "elevation = [60, -30]", r"target.elevation must be \[low, high\] in degrees"),
    ("target", "elevation = [-100, 60]", r"target.elevation must be \[low, high\] in degrees"),
    # Strings where numbers are meant: named, never "could not convert string to float".
    ("target", 'distance = "far"', r"target.distance must be a distance in bounding radii .* got 'far'"),
    ("target", 'elevation = ["a", "b"]', r"target.elevation must be \[low, high\] in degrees.* got \['a', 'b'\]"),
    ("target", 'up = "y"', r"target.up must be a non-zero vector \[x, y, z\], got 'y'"),
    ("scene", "environment = 5", r"scene.environment must be \"sky\", an image file or a cube-map folder"),
    ("scene", "preset = 5", r"scene.preset must be a preset name"),
    ("fit", "params = [1]", r"fit.params must be a non-empty list of parameter names"),
    ("fit", 'params = ["roughness", "roughness"]', r"fit.params names 'roughness' twice"),
    # Sizes past the limits (before memory or time runs out).
    ("target", "views = 100000", r"target.views must be an integer in \[1, 256\], got 100000"),
    ("target", "held_out = 300", r"target.held_out must be an integer in \[0, 256\], got 300"),
    ("target", "resolution = [100000, 100000]", r"target.resolution .* each side in \[8, 4096\]"),
    ("target", "views = 200\nresolution = 1024", r"target: 202 views of 1024x1024 are .* pixels, more than"),
    ("target", "spp = 1000000", r"target.spp must be an integer in \[1, 4096\], got 1000000"),
    ("fit", "metric_resolution = 20000", r"fit.metric_resolution must be an integer in \[2, 4096\], got 20000"),
    ("fit", "max_resolution = 100000", r"fit.max_resolution must be \"auto\" or an integer in \[2, 4096\]"),
    ("fit", "start_resolution = 100000", r"fit.start_resolution must be an integer in \[2, 4096\]"),
    ("fit", "spp = 100000", r"fit.spp must be an integer in \[1, 4096\]"),
    ("fit", "lr = 1e300", r"fit.lr must be at most 100"),
    ("scene", "max_depth = 1000000", r"scene.max_depth must be an integer in \[2, 64\]"),
    ("fit", "seed = 10000000000", r"fit.seed must be an integer in \[0, 65535\]"),
    # Adam divides by 1 - beta**t; a guard factor <= 1 stops every fit.
    ("fit", "beta1 = 1", r"fit.beta1 must be a number in \[0, 1\)"),
    ("fit", "detail_decay = -1", r"fit.detail_decay must be a number in \[0, 20\]"),
    ("fit", 'analysis = "no"', r"fit.analysis must be true or false, got 'no'"),
    ("fit", "beta2 = 1", r"fit.beta2 must be a number in \(0, 1\)"),
    ("fit", "divergence_factor = 0.5", r"fit.divergence_factor must be a number > 1"),
    # Keys that the chosen mode would silently ignore.
    ("target", 'images = "photos"', r"target.images is read only with synthetic = false"),
]


@pytest.mark.parametrize("table,line,message", BAD_VALUES, ids=[c[1] for c in BAD_VALUES])
def test_a_bad_value_is_one_line_naming_the_file_and_the_key(tmp_path, table, line, message):
    path = write(tmp_path, with_line(table, line))
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: "), "the message names the file first"
    assert "\n" not in str(info.value)


def test_a_key_that_only_places_synthetic_cameras_is_refused_with_images(tmp_path):
    text = with_line("target", 'synthetic = false\nimages = "photos"').replace("init = {roughness = 0.4}", "")
    with pytest.raises(ConfigError, match=r"target.views has no effect with synthetic = false"):
        load_config(write(tmp_path, text))
    text = text.replace("views = 6\n", "").replace("resolution = 64\n", "")
    config = load_config(write(tmp_path, text))
    assert config.target.images == "photos"


def test_the_bad_values_end_the_command_with_one_line_and_status_2(tmp_path, capsys):
    for table, line in (("fit", "lr = nan"), ("target", 'distance = "far"'), ("target", "views = 100000")):
        path = write(tmp_path, with_line(table, line))
        code = run_fit_command(path, tmp_path / "out")
        err = capsys.readouterr().err.strip()
        key = f"{table}.{line.split('=')[0].strip()}"
        assert code == 2 and err.startswith(f"pbrfit: error: {path}: {key} ") and "\n" not in err, err
        assert not (tmp_path / "out").exists(), "a refused config writes nothing"


def test_good_edge_values_are_accepted(tmp_path):
    """The limits are inclusive, and the example values of the docs load."""
    text = with_line("target", "views = 254\nheld_out = 2\nresolution = [8, 4096]\ndistance = 1000\n"
                               "elevation = [10, 10]\nup = [0, 0, 1]")
    text = text.replace("[fit]\n", "[fit]\nbeta1 = 0\nseed = 65535\nlr = 100\nseconds = 1e9\n"
                                   "ranges = {roughness = [0, 0.5]}\n").replace("roughness = 0.4", "roughness = 0.5")
    config = load_config(write(tmp_path, text))
    assert config.target.resolution == [8, 4096] and config.target.up == [0.0, 0.0, 1.0]
    assert config.fit.ranges == {"roughness": [0, 0.5]}
