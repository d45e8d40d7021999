"""The progress bar of a fit: it counts the budget that binds, and names what is being fitted.

With ``seconds = 120`` and ``iterations = 100000`` a bar of steps predicted an
hour and a half for a run that ends in two minutes. So the bar counts seconds
when the time budget will end the fit first (judged from the first steps'
pace), and steps otherwise; its description shows each map's current level.
"""
from __future__ import annotations

import time


class Progress:
    def __init__(self, run):
        self.run = run
        self.bar = None
        self.time_bound = None
        settings = run.settings
        if not settings.progress:
            return
        from tqdm import tqdm

        self.time_bound = bool(settings.seconds) and self._time_binds()
        if self.time_bound:
            self.bar = tqdm(total=float(settings.seconds), initial=round(run.state.elapsed, 1), unit="s",
                            desc=self._description(), dynamic_ncols=True, leave=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}"
                                       "{postfix}]")
        else:
            self.bar = tqdm(total=settings.iterations, initial=run.state.step, unit="step", desc=self._description(),
                            dynamic_ncols=True, leave=True)

    @staticmethod
    def binds_on_time(seconds, iterations: int, steps_done: int, step_seconds: float | None) -> bool:
        """Whether the time budget ends the fit before the step budget, at ``step_seconds`` per step."""
        if not seconds:
            return False
        if not step_seconds:
            return True
        return (iterations - steps_done) * step_seconds > seconds

    def _time_binds(self) -> bool:
        run = self.run
        pace = run.state.elapsed / run.state.step if run.state.step else getattr(run, "step_seconds", None)
        return self.binds_on_time(run.settings.seconds, run.settings.iterations, run.state.step, pace)

    @property
    def total(self):
        return None if self.bar is None else self.bar.total

    def _description(self) -> str:
        run = self.run
        parts = []
        for fp in run.problem.fitted:
            if fp.kind == "map":
                parts.append(f"{fp.name} {fp.levels[run.latents.levels[fp.key]]}²")
            else:
                parts.append(f"{fp.name} (constant)")
        return "pbrfit " + ", ".join(parts)

    def update(self, run):
        if self.bar is None:
            return
        self.bar.set_description(self._description(), refresh=False)
        last = run.state.history[-1] if run.state.history else {}
        post = {"loss": f"{last.get('loss', float('nan')):.3g}"}
        if self.time_bound:
            post["step"] = run.state.step
            self.bar.update(max(0.0, round(run.state.elapsed, 1) - self.bar.n))
        else:
            self.bar.update(run.state.step - self.bar.n)
        self.bar.set_postfix(post, refresh=False)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class AnalysisStages:
    """The analysis after the last step, stage by stage: a bar of its stages where the fit shows progress (the
    analysis of an 8-view WaterBottle takes one to three minutes, after the fit's own bar has closed), and each
    stage's seconds for ``report.json`` (``analysis_stages``: where the time after the budget goes).

    ``begin(name)`` ends the stage under way (its time is the time since it began) and starts ``name``;
    ``close()`` ends the last. A stage a fit does not need (no constant to polish, no decayed map) is not begun,
    and the bar ends full."""

    #: Every stage, in the order an analysis runs them (the bar's total).
    NAMES = ("release", "polish", "uncertainty", "candidates", "refit", "start check", "detail check", "flips",
             "region distance")

    def __init__(self, show: bool):
        self.seconds = {}
        self.bar = None
        if show:
            from tqdm import tqdm

            # No rate or time left: the stages differ in cost by a hundredfold.
            self.bar = tqdm(total=len(self.NAMES), desc="pbrfit analysis", dynamic_ncols=True, leave=False,
                            bar_format="{desc}: {n}/{total} stages done [{elapsed}{postfix}]")
        self._current, self._since = None, time.perf_counter()

    def _end(self):
        now = time.perf_counter()
        if self._current is not None:
            self.seconds[self._current] = self.seconds.get(self._current, 0.0) + now - self._since
        self._since = now

    def begin(self, name: str):
        self._end()
        self._current = name
        if self.bar is not None:
            if name in self.NAMES:  # the stages passed over count as done
                self.bar.update(max(0, self.NAMES.index(name) - self.bar.n))
            self.bar.set_postfix_str(name)

    def close(self):
        self._end()
        self._current = None
        if self.bar is not None:
            self.bar.update(self.bar.total - self.bar.n)
            self.bar.close()


def no_stages(name: str):
    """``AnalysisStages.begin`` for a caller that keeps no account (a test, a benchmark)."""


__all__ = ["Progress", "AnalysisStages", "no_stages"]
