"""The progress bar of a fit: it counts the budget that binds, and names what is being fitted.

With ``seconds = 120`` and ``iterations = 100000`` a bar of steps predicted an
hour and a half for a run that ends in two minutes. So the bar counts seconds
when the time budget will end the fit first (judged from the first steps'
pace), and steps otherwise; its description shows each map's current level.
"""
from __future__ import annotations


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


__all__ = ["Progress"]
