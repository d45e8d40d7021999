"""The frozen step (fitting/step.py): safe to run twice in a process, and the same fit as the traced step.

Each check runs in a subprocess: a heap corruption must fail this test, not
take the whole test run down with it.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys
sys.path.insert(0, {root!r}); sys.path.insert(0, {fixtures!r})
import materials
from fitting import fit, optimize
from fit_fixtures import colour_sphere_scene, make_config, sphere_scene, stripes

def one(frozen, start, top, name="roughness"):
    optimize.FROZEN = frozen
    recordings = []
    scene = sphere_scene(stripes()) if name == "roughness" else colour_sphere_scene()
    # The colour start off: only the steps may move the colour map (the start moves it before the first step).
    config = make_config(scene, [name], iterations=8, start_resolution=start, max_resolution=top,
                         colour_start=name == "roughness")
    result = fit(config, hooks=(lambda run: recordings.append(run.view_loss.recordings),))
    return {{"status": result.status, "map": result.maps[name].ravel().tolist(),
            "loss": [h["loss"] for h in result.report["history"]], "recordings": recordings,
            "step": result.report["step"]}}

runs = {{}}
# A map at its texture's own resolution (16², once a crash inside the recording), then a two-level ladder
# (4 -> 8: two recordings), then the same again: two frozen fits of a map in one process, and a third.
for name, start, top in (("at16", 16, 16), ("ladder", 4, 8), ("ladder_again", 4, 8)):
    runs[name] = one(True, start, top)
runs["at16_traced"] = one(False, 16, 16)
runs["ladder_traced"] = one(False, 4, 8)
# A 3-channel map: its texture stores a copy of the leaf, made outside the recording (the gradient must cross
# that edge: once every frozen colour map stayed at its start).
runs["colour"] = one(True, 8, 8, "base_color")
runs["colour_traced"] = one(False, 8, 8, "base_color")

def refitted(frozen):
    # The refit of a two-value roughness model (fitting.refine) on the stripes sphere, its steps frozen or
    # traced: the fit's analysis runs it on every map whose chosen model has few values.
    import numpy as np
    from fitting.losses import l2
    from fitting.problem import Problem
    from fitting.select import Candidate
    from fitting.refine import refit
    from types import SimpleNamespace
    from fitting.regions import Partition
    problem = Problem.build(make_config(sphere_scene(stripes()), ["roughness"], iterations=1))
    labels = np.zeros((8, 8), np.int64)
    labels[:, 4:] = 1
    answer = np.where(labels[..., None] == 0, 0.4, 0.6)  # (8, 8, 1): the fixture's map grid
    candidate = Candidate("regions", answer, None, 2, "halves", SimpleNamespace(partition=Partition("halves", labels)))
    key = problem.fitted[0].key
    out = refit(problem, {{key: candidate}}, l2, spp=4, seed=3, lr=0.05, steps=24, frozen=frozen)
    return {{"map": out[key].ravel().tolist()}}

runs["refit"] = refitted(True)
runs["refit_traced"] = refitted(False)
print("RESULT" + json.dumps(runs))
"""


def run_script():
    code = SCRIPT.format(root=str(ROOT), fixtures=str(ROOT / "tests" / "fitting"))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONFAULTHANDLER="1"))
    assert done.returncode == 0, f"exit {done.returncode}:\n{done.stderr[-3000:]}"
    line = next(line for line in done.stdout.splitlines() if line.startswith("RESULT"))
    return json.loads(line[len("RESULT"):])


def test_frozen_fits_run_twice_and_match_the_traced_fit():
    runs = run_script()
    for name, run in runs.items():
        assert run.get("status", "completed") == "completed", name
    # Recorded at a level's start only (Dr.Jit records a level twice when its first replay's dry run needs
    # sizes it did not know): a new seed, view or learning rate every step replays the recording.
    at16 = runs["at16"]["recordings"]
    assert at16[0] <= 2 and at16[-1] == at16[0], f"re-recorded during the fit: {at16}"
    ladder = runs["ladder"]["recordings"]
    assert ladder[-1] <= 4 and ladder[-1] == ladder[len(ladder) // 2 + 1], f"re-recorded within a level: {ladder}"
    assert runs["at16_traced"]["recordings"][-1] == 0
    # Replays compute what tracing computes (up to float rounding in a different kernel split).
    pairs = (("at16", "at16_traced"), ("ladder", "ladder_traced"), ("ladder_again", "ladder_traced"),
             ("colour", "colour_traced"), ("refit", "refit_traced"))
    for frozen, traced in pairs:
        np.testing.assert_allclose(runs[frozen]["map"], runs[traced]["map"], atol=2e-4,
                                   err_msg=f"{frozen} differs from {traced}")
        if frozen == "refit":
            continue
        np.testing.assert_allclose(runs[frozen]["loss"], runs[traced]["loss"], rtol=1e-3,
                                   err_msg=f"{frozen}'s losses differ from {traced}'s")
    # And the fit moved: a test of equal numbers must not pass on maps that never left their start (0.5, the
    # middle of the range; after 8 steps the model chosen may be a constant, so its spread is not the test).
    assert np.max(np.abs(np.asarray(runs["ladder"]["map"]) - 0.5)) > 1e-3
    # A colour map moved too, by its steps alone (once a frozen fit's colour maps stayed at their start while
    # the traced fit's moved), and its steps replayed like the others.
    assert np.max(np.abs(np.asarray(runs["colour"]["map"]) - 0.5)) > 1e-3
    assert runs["colour"]["step"] == "frozen" and runs["ladder"]["step"] == "frozen"
    # The refit moved its two values (from 0.4 and 0.6) and kept one value per region.
    refit = np.asarray(runs["refit"]["map"]).reshape(8, 8)
    assert np.ptp(refit[:, :4]) < 1e-6 and np.ptp(refit[:, 4:]) < 1e-6
    assert abs(refit[0, 0] - 0.4) > 1e-3 or abs(refit[0, 7] - 0.6) > 1e-3
    colour = runs["colour"]["recordings"]
    assert colour[0] <= 2 and colour[-1] == colour[0], f"re-recorded during the colour fit: {colour}"
