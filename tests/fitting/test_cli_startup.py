"""``pbrfit`` starts whatever the back end: ``--help`` always works, rendering fails in one line.

Each case runs the command in a fresh interpreter, as the installed ``pbrfit`` script does
(``from fitting.cli import main``), because the failures happen when Dr.Jit starts.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
OLD_LLVM = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"

BROKEN_BACKENDS = {
    "unknown_variant": {"PBRFIT_VARIANT": "nonsense"},
    "cuda_without_gpu": {"PBRFIT_VARIANT": "cuda_ad_rgb"},
    "llvm_15": {"DRJIT_LIBLLVM_PATH": OLD_LLVM},
}


def pbrfit(args, env_changes, cwd):
    env = {k: v for k, v in os.environ.items() if k not in ("DRJIT_LIBLLVM_PATH", "PBRFIT_VARIANT")}
    env.update(env_changes)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    code = "import sys; from fitting.cli import main; sys.exit(main())"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=120)


def skip_unless_broken(case):
    if case == "llvm_15" and not Path(OLD_LLVM).exists():
        pytest.skip(f"no {OLD_LLVM} on this machine")
    if case == "cuda_without_gpu":
        import drjit as dr

        if dr.has_backend(dr.JitBackend.CUDA):
            pytest.skip("this machine has a CUDA device: cuda_ad_rgb works here")


@pytest.mark.parametrize("case", list(BROKEN_BACKENDS))
def test_help_works_with_a_broken_backend(case, tmp_path):
    skip_unless_broken(case)
    result = pbrfit(["--help"], BROKEN_BACKENDS[case], tmp_path)
    assert result.returncode == 0, f"{case}: `pbrfit --help` failed:\n{result.stderr[-2000:]}"
    assert "usage: pbrfit" in result.stdout and "Traceback" not in result.stderr


@pytest.mark.parametrize("case", list(BROKEN_BACKENDS))
def test_render_with_a_broken_backend_fails_in_one_line(case, tmp_path):
    skip_unless_broken(case)
    result = pbrfit(["render", "skybox", "--size", "8x8", "--out", str(tmp_path / "sky.png")],
                    BROKEN_BACKENDS[case], tmp_path)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, f"{case}: exit status {result.returncode}:\n{result.stderr[-2000:]}"
    assert len(lines) == 1 and lines[0].startswith("pbrfit: error: "), f"{case}: {result.stderr[-2000:]}"
    named = {"unknown_variant": "nonsense", "cuda_without_gpu": "CUDA", "llvm_15": "LLVM 15"}[case]
    assert named in lines[0], f"{case}: the message does not say what is wrong: {lines[0]}"
    assert not (tmp_path / "sky.png").exists()


def test_library_names_raise_the_startup_problem():
    """``import fitting`` survives a broken back end, but using the library says why it cannot run."""
    code = ("import fitting\n"
            "try:\n    fitting.fit\nexcept Exception as exc:\n    print(type(exc).__name__, exc)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("DRJIT_LIBLLVM_PATH",)}
    env.update(PBRFIT_VARIANT="nonsense", PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.startswith("BackendError") and "nonsense" in result.stdout
