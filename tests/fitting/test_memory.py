"""Memory stays flat over a long fit (issue 14), and the history a fit keeps is bounded.

The RSS test runs ``benchmarks/memory_long_fit.py``'s fit (4 views at 8², 1 spp,
a 16² roughness map held at one level, the frozen step, the default and the only one
fast enough for a test of thousands of steps: traced, it took 720 s for 10 000 steps,
+3.7 % from step 1000, docs/performance.md) for 5000 steps in a
fresh interpreter and compares the resident set size at the end with that at
step 1000, after the first recordings and a warm-up in which RSS rises by
about 10 MB over some 1200 steps, then levels off (docs/performance.md). It is
half the benchmark's 10 000 steps so that it takes seconds (about 10 s on a
shared 2-core CPU), and it still catches a leak: one of the size the issue
reports (25 KB per step) adds 100 MB over these 4000 steps, far past the 5 %
allowed (checked: a deliberate 25 KB-per-step leak failed it).
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from fitting.state import HISTORY_POINTS, FitState, thinned

ROOT = Path(__file__).resolve().parents[2]


def test_rss_flat_over_a_long_tiny_fit(tmp_path):
    out = tmp_path / "memory.json"
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "memory_long_fit.py"), "--steps", "5000",
                           "--every", "100", "--out", str(out), "--no-chart"],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PBRFIT_FREEZE": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    run = json.loads(out.read_text())["runs"]["current"]
    assert run["status"] == "completed" and run["steps"] == 5000
    rss = {s["step"]: s["rss_mb"] for s in run["samples"]}
    early, late = rss[1000], rss[5000]
    assert late <= 1.05 * early, f"RSS grew from {early:.1f} MB at step 1000 to {late:.1f} MB at step 5000"


def test_history_kept_in_memory_and_checkpoint_is_bounded():
    state = FitState()
    recent = 50
    for step in range(1, 20_001):
        entry = {"step": step, "loss": 1.0 / step}
        if step % 10 == 0:
            entry["map_error"] = {"roughness": 1.0 / step}
        state.history.append(entry)
        state.compact(recent)
        assert len(state.history) <= 2 * HISTORY_POINTS + recent + 1
    steps = [h["step"] for h in state.history]
    assert steps == sorted(steps) and steps[0] == 1
    # The guards' window is whole: the last ``recent`` steps, one by one.
    assert steps[-recent:] == list(range(20_001 - recent, 20_001))
    # The older part still spans the fit and keeps its map errors.
    assert sum("map_error" in h for h in state.history) > HISTORY_POINTS // 4


def test_report_history_is_thinned_evenly_and_keeps_the_last():
    history = [{"step": i, "loss": float(i)} for i in range(1, 10_001)]
    for h in history[9::10]:
        h["map_error"] = {"x": 0.1}
    history[-1]["held_out_loss"] = 0.5
    thin = thinned(history)
    assert len(thin) <= HISTORY_POINTS + 1
    assert thin[0]["step"] == 1 and thin[-1]["step"] == 10_000 and "held_out_loss" in thin[-1]
    gaps = np.diff([h["step"] for h in thin if "map_error" not in h])
    assert gaps.max() <= 2 * np.median(gaps) + 1, "the plain entries are not evenly spaced"
    assert sum("map_error" in h for h in thin) >= HISTORY_POINTS // 2 - 1
    assert thinned(history[:100]) == history[:100], "a short history is kept whole"
