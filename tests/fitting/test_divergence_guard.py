"""The divergence guard (fitting/optimize.py) compares each view's loss with that view's own, not the raw loss.

With one view a step, a step's loss is mostly *which* view was drawn: on the course's metalness sphere its
8 views' losses ran from 6e-6 to 0.05. The running median of 25 raw losses then swings with the draw
alone, and once passed 20x its smallest on a healthy fit (the "frozen fit diverged" of
docs/performance.md). These tests feed the guard the metalness views' loss levels in the order the fit
draws them, with per-step noise and no trend at all (a fit that neither improves nor diverges).
"""
from types import SimpleNamespace

import numpy as np
import pytest

from fitting.optimize import MEDIAN_WINDOW, FitRun, _Stop
from fitting.state import FitState
from fitting.step import step_views

#: Late per-view losses measured on the metalness sphere (benchmarks/fit_vs_baseline.py case (b), 2000 steps).
VIEW_LEVELS = np.array([0.012, 6.4e-6, 0.027, 0.0015, 0.046, 0.020, 0.015, 0.0013])
STEPS = 2000


def guard_only_run() -> FitRun:
    """A FitRun with only what recording a step and its guard read (no scene, no renders)."""
    run = FitRun.__new__(FitRun)
    run.settings = SimpleNamespace(divergence_factor=20.0)
    run.state = FitState()
    run.final = {}
    run.problem = SimpleNamespace(map_errors=lambda answers: {})
    run.latents = SimpleNamespace(snapshot=lambda: {})
    return run


def steady_losses(seed: int = 0) -> tuple[list, list]:
    """Each step's view (as the fit draws them: seed 0, 1 of 8) and its loss: the view's level, 30 % noise."""
    rng = np.random.default_rng(seed)
    views = [step_views(0, step, len(VIEW_LEVELS), 1)[0] for step in range(STEPS)]
    return views, [float(VIEW_LEVELS[v] * rng.lognormal(0.0, 0.3)) for v in views]


def raw_median_ratio(losses: list) -> float:
    """The largest ratio of the raw loss's running median to its smallest one before it (the old guard)."""
    medians = [np.median(losses[i - MEDIAN_WINDOW:i]) for i in range(MEDIAN_WINDOW, len(losses) + 1)]
    return max(m / min(medians[:i + 1]) for i, m in enumerate(medians))


def record(run: FitRun, view: int, loss: float):
    run.state.step += 1
    run._record(0.01, loss, [view], [loss])


def test_which_view_is_drawn_does_not_stop_a_steady_fit():
    views, losses = steady_losses()
    # The scenario is the one that stopped healthy fits: the raw loss's median alone swings past 20x.
    assert raw_median_ratio(losses) > 20.0
    run = guard_only_run()
    for view, loss in zip(views, losses):
        record(run, view, loss)  # must not raise
    assert run.state.step == STEPS and run.state.best_median is not None
    assert set(run.state.view_reference) == {str(v) for v in range(len(VIEW_LEVELS))}
    relative = [h["relative_loss"] for h in run.state.history[-MEDIAN_WINDOW:]]
    assert 0.2 < np.median(relative) < 5.0, "a steady view's loss over its first is near 1"


def test_a_fit_whose_every_view_gets_worse_is_stopped():
    views, losses = steady_losses()
    run = guard_only_run()
    for view, loss in zip(views[:500], losses[:500]):
        record(run, view, loss)
    with pytest.raises(_Stop) as stop:
        for view, loss in zip(views[500:], losses[500:]):
            record(run, view, 30.0 * loss)
    assert stop.value.status == "diverged" and "running median" in stop.value.message
    assert run.state.step < 500 + 2 * MEDIAN_WINDOW, "stopped within a window or two of the jump"


def test_view_references_survive_the_checkpoint_and_an_older_one_restarts_the_guard():
    run = guard_only_run()
    views, losses = steady_losses()
    for view, loss in zip(views[:100], losses[:100]):
        record(run, view, loss)
    data = run.state.to_json()
    again = FitState.from_json(data, "state.npz")
    assert again.view_reference == run.state.view_reference and again.best_median == run.state.best_median
    # A checkpoint from before the relative loss: its best median was of raw losses, so the guard restarts.
    older = {key: value for key, value in data.items() if key != "view_reference"}
    restored = FitState.from_json(older, "state.npz")
    assert restored.view_reference == {} and restored.best_median is None
