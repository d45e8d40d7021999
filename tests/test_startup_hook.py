"""The start-up hook ``pbrfit-llvm.pth``: ``import mitsuba`` first still gets a libLLVM >= 16.

A ``.pth`` file runs when its folder becomes a site directory; ``site.addsitedir`` on a folder
holding the repository's hook is exactly what interpreter start-up does with site-packages,
so these tests run the hook that ships, not a copy of its logic. (That pip puts the file into
site-packages, for an editable and a regular install, is checked by
``test_the_installed_hook_runs_at_start_up`` wherever this checkout is the installed one.)
"""
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from materials import _backend

ROOT = Path(__file__).resolve().parents[1]
HOOK = ROOT / "pbrfit-llvm.pth"

LOADED_LLVM = "[l.split()[-1] for l in open('/proc/self/maps') if 'libLLVM' in l][0]"
MITSUBA_FIRST = (
    "import drjit as dr\n"
    f"print('loaded', {LOADED_LLVM})\n"
    "import mitsuba as mi\n"
    "mi.set_variant('llvm_ad_rgb')\n"
    "import materials\n"
    "scene = mi.load_dict({'type': 'scene', 'integrator': {'type': 'direct'},\n"
    "    'sensor': {'type': 'perspective', 'fov': 30, 'film': {'type': 'hdrfilm', 'width': 8, 'height': 8}},\n"
    "    'ball': {'type': 'sphere', 'center': [0, 0, 4], 'bsdf': {'type': 'phong', 'diffuse': 0.5}},\n"
    "    'light': {'type': 'point', 'position': [0, 0, 0], 'intensity': 20.0}})\n"
    "image = mi.render(scene, spp=4).numpy()\n"
    "print('rendered', float(image[..., :3].mean()))\n"
)


def run(code: str, site_dir=None, **env_changes) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter without DRJIT_LIBLLVM_PATH; ``site_dir`` is added as a site directory first."""
    env = {k: v for k, v in os.environ.items() if k not in ("DRJIT_LIBLLVM_PATH", "PBRFIT_VARIANT")}
    env["PYTHONPATH"] = str(ROOT)
    env.update(env_changes)
    if site_dir is not None:
        code = f"import site; site.addsitedir({str(site_dir)!r})\n" + code
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT,
                          timeout=120)


@pytest.fixture
def hook_dir(tmp_path):
    folder = tmp_path / "site"
    folder.mkdir()
    shutil.copy(HOOK, folder / HOOK.name)
    return folder


def needs_linux():
    if not sys.platform.startswith("linux"):
        pytest.skip("the hook acts on Linux only (/proc/self/maps, DRJIT_LIBLLVM_PATH)")
    if _backend.find_libllvm() is None:
        pytest.skip("no libLLVM >= 16 on this machine for the hook to choose")


def check_mitsuba_first(result):
    assert result.returncode == 0, f"the process failed or aborted ({result.returncode}):\n{result.stderr[-2000:]}"
    lines = dict(line.split(" ", 1) for line in result.stdout.strip().splitlines())
    version = _backend.llvm_version_from_path(lines["loaded"])
    assert version and version[0] >= _backend.MIN_LLVM_MAJOR, f"Dr.Jit loaded {lines['loaded']}"
    assert float(lines["rendered"]) > 0.01, f"the phong ball rendered black: {result.stdout}"


def test_hook_makes_import_mitsuba_first_work(hook_dir):
    needs_linux()
    check_mitsuba_first(run(MITSUBA_FIRST, site_dir=hook_dir))


def test_hook_is_cheap_and_keeps_the_users_setting(hook_dir):
    code = "import os, sys\nprint(os.environ.get('DRJIT_LIBLLVM_PATH'), 'drjit' in sys.modules, 'mitsuba' in sys.modules)\n"
    kept = run(code, site_dir=hook_dir, DRJIT_LIBLLVM_PATH="/opt/my/libLLVM-19.so")
    assert kept.returncode == 0 and kept.stdout.split() == ["/opt/my/libLLVM-19.so", "False", "False"], kept
    if sys.platform.startswith("linux") and _backend.find_libllvm():
        chosen = run(code, site_dir=hook_dir)
        assert chosen.stdout.split() == [_backend.find_libllvm(), "False", "False"], chosen


def test_hook_never_stops_the_interpreter(hook_dir, tmp_path):
    """Without its module (a half-removed install) the hook does nothing, silently."""
    result = run("print('started')", site_dir=hook_dir, PYTHONPATH=str(tmp_path))
    assert result.returncode == 0 and result.stdout.strip() == "started" and result.stderr == "", result


def test_the_installed_hook_runs_at_start_up():
    """Where pbrfit is installed from this checkout: no site.addsitedir, the interpreter runs the hook."""
    needs_linux()
    installed = Path(sysconfig.get_paths()["purelib"]) / HOOK.name
    if not installed.is_file() or installed.read_text() != HOOK.read_text():
        pytest.skip(f"this environment has no (or another) {HOOK.name}: pbrfit is installed from elsewhere")
    check_mitsuba_first(run(MITSUBA_FIRST))
