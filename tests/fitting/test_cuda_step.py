"""The fit step on ``cuda_ad_rgb`` (issue 14): a few frozen steps where a GPU answers, skipped otherwise.

It runs in a fresh interpreter that chooses the CUDA variant before importing
``materials`` (Python plugins belong to the variant active when they were
defined, so one process cannot hold both).
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PROBE = "import mitsuba as mi; mi.set_variant('cuda_ad_rgb'); import drjit as dr; dr.eval(dr.cuda.Float(1) + 1)"

SCRIPT = r"""
import json, sys, time
sys.path.insert(0, {root!r}); sys.path.insert(0, {fixtures!r})
import mitsuba as mi
mi.set_variant("cuda_ad_rgb")
import materials, drjit as dr
from fitting import fit
from fit_fixtures import make_config, sphere_scene, stripes
steps = []
config = make_config(sphere_scene(stripes()), ["roughness"], iterations=12, start_resolution=8, max_resolution=8)
result = fit(config, hooks=(lambda run: steps.append((run.state.step, run.state.elapsed)),))
print("RESULT" + json.dumps({{"variant": mi.variant(), "status": result.status,
      "rmse": result.report["params"]["roughness"]["rmse_seen"],
      "rmse_initial": result.report["params"]["roughness"]["rmse_initial"],
      "steps_per_second": (steps[-1][0] - steps[1][0]) / (steps[-1][1] - steps[1][1])}}))
"""


def cuda_answers() -> bool:
    """Whether Mitsuba has the CUDA variant and a GPU runs a kernel (in a subprocess: a failed CUDA start-up
    must not touch this process)."""
    try:
        import mitsuba as mi

        if "cuda_ad_rgb" not in mi.variants():
            return False
        return subprocess.run([sys.executable, "-c", PROBE], capture_output=True, timeout=120).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@pytest.mark.skipif(not cuda_answers(), reason="no cuda_ad_rgb variant or no GPU answering")
def test_fit_steps_on_cuda():
    code = SCRIPT.format(root=str(ROOT), fixtures=str(ROOT / "tests" / "fitting"))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, PYTHONFAULTHANDLER="1"))
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(next(l for l in done.stdout.splitlines() if l.startswith("RESULT"))[len("RESULT"):])
    assert result["variant"] == "cuda_ad_rgb"
    assert result["status"] == "completed"
    assert result["rmse"] < result["rmse_initial"], "the map did not move toward the truth on the GPU"
    print(f"cuda_ad_rgb: {result['steps_per_second']:.1f} steps/s")
