"""The fitting loop: ``fit(config, out_dir) -> FitResult``, a short loop over the parts of ``fitting/``.

The parts, each in its module:

- ``Problem`` (problem.py): scene, fitted parameters, views, targets, coverage;
- ``Latents`` (latents.py): the Dr.Jit latents on ``drjit.opt.Adam``, and their averages;
- ``colour_start`` (colour_start.py): the colour maps' start from the targets, before the first step;
- ``render_loss`` (step.py): one differentiable step's loss and gradients;
- ``FitState`` and the checkpoint (state.py);
- ``OutputFolder`` and everything written (outputs.py);
- ``choose_released`` (release.py), ``texel_uncertainty`` (uncertainty.py) and ``select_models`` (select.py),
  once at the end.

One step: pick the step's views (seeded by (seed, step), so a resumed fit
draws the same ones), render them with the current physical values and
backpropagate, skip the step if a gradient is not finite (the guard halves
the rate and counts it), else take an Adam step at the scheduled rate (each map's detail beyond its
ladder's coarser level then decaying a little: ``Latents.shrink_detail``) and fold
the latents into their running averages; for the budget's last ``fit.detail_release`` the decay is off, and a
copy of the latents goes on with it on the same views and seeds, each such step rendering both (release.py).
Every ``checkpoint_every`` steps the checkpoint, maps, report, chart and page are written. The clock that the
``seconds`` budget counts is the steps' own: metrics, checkpoints and pictures
are not charged to it, nor is compiling a ladder level's kernels (a throw-away
step at the new shapes, before the clock resumes: ``compile_seconds``). Charged,
a compile of several seconds pushed the progress past the next level's start
during the step that paid for it, and the ladder skipped its levels one step
each (a 40-s TwoSidedPlane fit spent 20 s in four such steps).

After the last step, ``FitRun.analyse`` keeps each map from the decayed or the released branch as the views
prefer (release.py),
gives every texel an uncertainty (uncertainty.py) and keeps,
per parameter, the simplest model the views support (select.py: the map, one constant, or the start);
its time is reported apart (``analysis_seconds``), not charged to the budget. ``fit.analysis = false`` skips
it (the report warns; a resume with it on analyses the finished fit).

Guards: ``max_skipped`` non-finite steps in a row, or a running median of the
relative loss (each view's loss over that view's first: ``FitState.relative_loss``)
``divergence_factor`` times above the smallest one seen, stop the fit with
status ``"diverged"``; the best state is kept and written. A median over
25 steps is the reference because a single best value of a noisy loss can be
near zero (a healthy fit stopped at step 12 when its smoothed loss passed 20x
such a value, while its map error was still falling).
"""
from __future__ import annotations

import gc
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import drjit as dr
import mitsuba as mi

from . import losses
from .colour_start import colour_start
from .config import FitConfig, to_dict
from .latents import Latents
from .metrics import psnr
from .outputs import (OutputFolder, loss_chart, write_coverage, write_index, write_json, write_map,
                      write_side_by_side, write_truth_and_error, write_uncertainty)
from .polish import polish_constants, polished_keys
from .problem import Problem
from .progress import AnalysisStages
from .regions import partitions
from .release import choose_released, other_versions
from .resample import level_for
from .select import select_models
from . import uncertainty
from .uncertainty import region_distances, summarise, texel_uncertainty, warning_for
from .state import (CHECKPOINT_NAME, FitError, FitState, check_arrays, read_checkpoint, thinned,
                    write_checkpoint)
from .step import ViewLoss, render_loss, render_view_losses, step_views

#: Map errors against a known truth go into the history every this many steps (they cost a host copy).
METRICS_EVERY = 10
#: Record the step's render and backward pass once and replay them (fitting/step.py; 1.70x a forward render
#: against 2.85x traced at 128² / 8 spp, a colour map's 1.65x against 3.02x: docs/performance.md). On by
#: default; ``PBRFIT_FREEZE=0`` traces every step instead.
#: (It was off for a while: a frozen metalness fit "diverged" at step 1705; the guard was fooled by which views
#: were drawn, not by the replays, which match the traced step at every step: docs/performance.md.)
FROZEN = os.environ.get("PBRFIT_FREEZE", "1") != "0"
#: Steps in the running median that the divergence guard compares.
MEDIAN_WINDOW = 25
#: The judge's samples per pixel after the last step (the release's choice, the model selection and the refit):
#: ``JUDGE_SPP_FACTOR`` times a step's, at least ``JUDGE_MIN_SPP``.
JUDGE_MIN_SPP, JUDGE_SPP_FACTOR = 16, 4
#: ``report.json``'s word where a parameter's ``noise_factor`` is None (``fitting.uncertainty``).
NOISE_FACTOR_UNMEASURED = ("the estimate of its pixels' noise (sums of products of independent renders) came out "
                           "negative, their own noise outweighing it: not measured; its sigma takes the mean pixel's "
                           "noise")
#: After the last step, the fitted constants take judged Gauss-Newton steps before the analysis (fitting/polish.py);
#: False: the analysis starts from the optimiser's answers, as before (read at each analysis).
POLISH = True
#: The report's warning for a fit run with ``fit.analysis = false``: its maps carry no sigma and no model choice.
ANALYSIS_OFF = ("analysis off (fit.analysis = false): the maps are the optimiser's estimates, with no uncertainty "
                "and no model chosen; run again with --resume and fit.analysis = true to analyse them")


@dataclass
class FitResult:
    status: str  # "completed", "interrupted", "diverged", "failed"
    message: str
    maps: dict  # name -> physical array at the fitted resolution
    report: dict
    out_dir: Path | None = None
    params: list = field(default_factory=list)  # the FittedParam objects


class _Stop(Exception):
    def __init__(self, status: str, message: str):
        super().__init__(message)
        self.status, self.message = status, message


#: The prefix of the decayed branch's arrays in a checkpoint (fitting/release.py).
DECAYED = "decayed::"


def schedule(name: str, progress: float, final_fraction: float) -> float:
    """Learning-rate multiplier at ``progress`` in [0, 1]."""
    p = min(max(progress, 0.0), 1.0)
    if name == "constant":
        return 1.0
    if name == "step":
        return 1.0 if p < 0.5 else (0.3 if p < 0.8 else 0.1)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * p))


def fingerprint(config: FitConfig) -> dict:
    """The config as checked on resume: everything but the budget, the display and whether the finished fit is
    analysed may not change."""
    data = to_dict(config)
    for name in ("iterations", "seconds", "progress", "checkpoint_every", "analysis"):
        data["fit"].pop(name, None)
    from .outputs import strict_json

    return strict_json(data)


class FitRun:
    """One fit in progress: the problem, the latents and the state, and the step that moves them."""

    def __init__(self, problem: Problem, grad_hook=None):
        self.problem, self.settings = problem, problem.config.fit
        self.latents = Latents(problem.fitted, self.settings.beta1, self.settings.beta2,
                               self.settings.detail_decay)
        self.state = FitState()
        self.loss_fn = losses.get(self.settings.loss)
        self.grad_hook = grad_hook
        self.best = None
        self.view_loss = ViewLoss(problem, self.loss_fn, self.settings.spp, frozen=FROZEN)
        #: Filled by ``analyse``: the chosen answers, their sigma, the selection's evidence.
        self.final, self.sigma, self.selection, self.analysis_seconds = None, {}, {}, 0.0
        self.analysis_stages = {}  # {stage: seconds} of the analysis (fitting.progress.AnalysisStages)
        self.inflation = {}  # key -> the median factor on a texel's variance from its material's other maps
        self.correlation = {}  # key -> the median texel's correlation with its 2 x 2 tile (uncertainty.py)
        self.noise_factor = {}  # key -> its pixels' noise against the mean pixel's, by information (uncertainty.py)
        # key -> [per channel] the factors on its variance as one value: its material's others moved as wholes, those
        # and their maps scaled, and (a constant) each texel of those maps (uncertainty.py)
        self.whole_coupling, self.relative_coupling, self.texel_coupling = {}, {}, {}
        self.sigma_terms = {}  # key -> {term: variance}: what the chosen answer's sigma is made of (select.py)
        self.analysis_error = None
        self.analysis_notes = []
        #: Seconds spent compiling kernels off the clock: before the first step and at each ladder level.
        self.compile_seconds = 0.0
        #: What ``fitting.colour_start`` did before the first step (None: nothing, or a resumed fit).
        self.colour_start = None
        #: From the release on (fitting/release.py), the fit's decayed branch: a second set of latents that goes
        #: on with the decay on the very views and seeds of the released one; and the views' choice between the
        #: two branches' maps, by parameter name (filled by ``analyse``).
        self.decayed, self.release = None, {}
        self.other_versions = {}  # key -> release.OtherVersion: the version of a map the views did not tell apart
        #: {name: record}: the Gauss-Newton polish of each fitted constant after the last step (fitting/polish.py)
        self.polish = {}

    # -------------------------------------------------------------- start / restore
    def start(self):
        starts = {fp.key: self.problem.start_value(fp) for fp in self.problem.fitted}
        for fp in self.problem.fitted:
            self.latents.set_physical(fp, starts[fp.key], 0)
        # "Above the start" compares with the start the config gives, before the colour start moves it.
        self.state.initial_error = self.problem.map_errors(self.answers())
        if self.settings.colour_start:
            found, record = colour_start(self.problem, starts, self.settings.spp, self.settings.seed)
            for fp in self.problem.fitted:
                if fp.key in found:
                    self.latents.set_physical(fp, found[fp.key], 0)
            if record:  # its renders replace steps: charged to the budget
                self.state.elapsed += record["seconds"]
                self.colour_start = {**record, "map_error": self.problem.map_errors(self.answers())}
        self.best = self.latents.snapshot()

    def restore(self, meta: dict, arrays: dict, path):
        check_arrays(path, self.problem.fitted, meta, arrays)
        self.state = FitState.from_json(meta["state"], path)
        self.latents.load_arrays(arrays, meta["levels"], meta["level_steps"])
        if self.state.released_at is not None:
            branch = {name[len(DECAYED):]: value for name, value in arrays.items() if name.startswith(DECAYED)}
            if not branch or "decayed_level_steps" not in meta:
                raise FitError(f"{path}: the checkpoint was released at step {self.state.released_at} but holds no "
                               "decayed branch; start again without --resume")
            check_arrays(path, self.problem.fitted, {"levels": meta["levels"],
                                                     "level_steps": meta["decayed_level_steps"]}, branch)
            self.decayed = self._branch()
            self.decayed.load_arrays(branch, meta["levels"], meta["decayed_level_steps"])
            self.latents.detail_decay = 0.0
        self.best = {key: mi.TensorXf(np.ascontiguousarray(arrays[f"best::{key}"], np.float32))
                     for key in self.latents.fitted if f"best::{key}" in arrays} or self.latents.snapshot()

    def checkpoint(self, config_print: dict) -> tuple[dict, dict]:
        arrays = self.latents.to_arrays()
        for key, latent in self.best.items():
            arrays[f"best::{key}"] = np.asarray(latent.numpy(), np.float32)
        meta = {"state": self.state.to_json(), "levels": dict(self.latents.levels),
                "level_steps": dict(self.latents.level_steps), "config": config_print,
                "targets": self.problem.digest}
        if self.decayed is not None:
            arrays.update({DECAYED + name: value for name, value in self.decayed.to_arrays().items()})
            meta["decayed_level_steps"] = dict(self.decayed.level_steps)
        return meta, arrays

    # -------------------------------------------------------------- the step
    def progress(self) -> float:
        p = self.state.step / self.settings.iterations
        if self.settings.seconds:
            p = max(p, self.state.elapsed / self.settings.seconds)
        return p

    def done(self) -> bool:
        s = self.settings
        return self.state.step >= s.iterations or bool(s.seconds and self.state.elapsed >= s.seconds)

    def answers(self) -> dict:
        if self.final is not None:
            return dict(self.final)
        return {key: self.latents.estimate(key) for key in self.latents.fitted}

    @property
    def judge_spp(self) -> int:
        return max(JUDGE_MIN_SPP, JUDGE_SPP_FACTOR * self.settings.spp)

    def released_estimates(self) -> dict:
        """The answers the analysis starts from: each map decayed or released, as the views prefer
        (fitting/release.py; the choice goes into ``self.release``, the version not kept where the views did not
        tell it apart into ``self.other_versions``)."""
        estimates = self.answers()
        if self.decayed is not None:
            decayed = {fp.key: self.decayed.estimate(fp.key) for fp in self._releasable()}
            released = estimates
            estimates, self.release = choose_released(self.problem, released, decayed, self.judge_spp)
            self.other_versions = other_versions(self.problem, released, decayed, self.release)
        return estimates

    def analyse(self):
        """After the last step: every texel's uncertainty, then the simplest model the views support
        (fitting/uncertainty.py, fitting/select.py). Not charged to the budget: its time is reported apart."""
        t0 = time.perf_counter()
        stages = AnalysisStages(self.settings.progress)
        try:
            self._analyse(stages)
        finally:
            stages.close()
        self.analysis_stages = {name: round(seconds, 3) for name, seconds in stages.seconds.items()}
        self.analysis_seconds = time.perf_counter() - t0

    def _analyse(self, stages: AnalysisStages):
        if self.decayed is not None:
            stages.begin("release")
        estimates = self.released_estimates()
        step_variance, polish_warning = {}, None
        if POLISH and polished_keys(self.problem):  # read here, so that a reanalysis can turn it off
            stages.begin("polish")
            polished = polish_constants(self.problem, estimates, self.judge_spp, self.settings.seed)
            estimates, step_variance, self.polish = polished.answers, polished.step_variance, polished.record
            polish_warning = polished.warning
        stages.begin("uncertainty")
        spread = {key: self.latents.iterate_spread(key) for key in self.latents.fitted}
        # The regions each map's simpler models are built on: the curvature of each moved as one is measured with
        # the texels' (for a region model's distance from the optimum, ``_with_region_distance``).
        offered = {fp.key: partitions(self.problem, fp, estimates) for fp in self.problem.fitted
                   if fp.kind == "map" and not fp.offset_invariant}
        found = texel_uncertainty(self.problem, estimates, spp=self.settings.spp, seed=self.settings.seed,
                                  spread=spread, partitions=offered, step_variance=step_variance)
        judge_spp = self.judge_spp
        chosen, selection, sigmas, terms = select_models(
            self.problem, estimates, found.sigma, judge_spp, found.constant_information, found.constant_sigma,
            refit_with={"loss_fn": self.loss_fn, "spp": judge_spp, "seed": self.settings.seed,
                        "lr": self.settings.constant_lr, "frozen": FROZEN},
            whole_variance=found.coupled_whole_variance(), terms=found.terms, constant_terms=found.constant_terms,
            offered=offered, other_versions=self.other_versions, begin=stages.begin)
        if uncertainty.REGION_DISTANCE:  # read here, so that a reanalysis can turn it off
            stages.begin("region distance")
            sigmas, terms = self._with_region_distance(chosen, selection, sigmas, terms, offered,
                                                       found.region_curvature or {})
        self.sigma = {key: np.asarray(sigmas.get(key, found.sigma[key]), np.float64) for key in found.sigma}
        self.sigma_terms = dict(terms)
        self.inflation = {key: float(np.median(value)) for key, value in found.inflation.items()}
        self.correlation = {key: float(np.median(value)) for key, value in (found.correlation or {}).items()}
        self.noise_factor = dict(found.noise_factor or {})
        self.whole_coupling = {key: [float(x) for x in np.ravel(value)]
                               for key, value in (found.whole_inflation or {}).items()}
        self.relative_coupling = {key: [float(x) for x in np.ravel(value)]
                                  for key, value in (found.relative_inflation or {}).items()}
        self.texel_coupling = {key: [float(x) for x in np.ravel(value)]
                               for key, value in (found.texel_inflation or {}).items()}
        self.final, self.selection = chosen, selection
        self.noise_variance = found.noise_variance
        self.analysis_notes = list(found.notes or []) + ([polish_warning] if polish_warning else [])

    def _with_region_distance(self, chosen, selection, sigmas, terms, offered, curvature) -> tuple[dict, dict]:
        """The sigmas and terms of the maps answered by regions, widened by how far each region's constant is from
        the views' optimum at the answer (``uncertainty.region_distances``), capped at the prior's spread."""
        picks = {}
        for fp in self.problem.fitted:
            entry = selection.get(fp.name, {})
            name = entry.get("regions")
            if entry.get("model") != "regions" or name not in curvature.get(fp.key, {}):
                continue
            partition = next(p for p in offered[fp.key] if p.name == name)
            picks[fp.key] = (partition.labels, curvature[fp.key][name])
        if not picks:
            return sigmas, terms
        distance = region_distances(self.problem, chosen, picks, self.settings.spp, self.settings.seed)
        sigmas, terms = dict(sigmas), dict(terms)
        for fp in self.problem.fitted:
            if fp.key in distance:
                prior = (fp.mapping.hi - fp.mapping.lo) ** 2 / 12.0
                sigmas[fp.key] = np.sqrt(np.minimum(np.asarray(sigmas[fp.key], np.float64) ** 2 + distance[fp.key],
                                                    prior))
                if fp.key in terms:
                    terms[fp.key] = dict(terms[fp.key], distance=terms[fp.key].get("distance", 0.0) + distance[fp.key])
        return sigmas, terms

    def _releasable(self) -> list:
        return [fp for fp in self.problem.fitted if fp.kind == "map"]

    def _branch(self) -> Latents:
        """Empty latents for the decayed branch, with the fit's decay (filled from the fit's at the release)."""
        return Latents(self.problem.fitted, self.settings.beta1, self.settings.beta2, self.settings.detail_decay)

    def _release(self):
        """For the budget's last ``fit.detail_release``: the decay off, and a copy of the latents (Adam's moments
        and averages too) that goes on with it, the decayed branch (fitting/release.py)."""
        s, state = self.settings, self.state
        if (state.released_at is not None or s.detail_release <= 0 or self.latents.detail_decay <= 0
                or self.progress() < 1.0 - s.detail_release or not self._releasable()):
            return
        self.decayed = self._branch()
        self.decayed.load_arrays(self.latents.to_arrays(), self.latents.levels, self.latents.level_steps)
        state.released_at = state.step
        self.latents.detail_decay = 0.0

    def _step_decayed(self, views: list, rates: dict):
        """The decayed branch's step on the released one's views and seeds: its answer is the one the fit would
        have reached without the release, step for step (a non-finite step is dropped, as the fit's is)."""
        branch = self.decayed
        render_view_losses(self.problem, branch, views, self.settings.spp, self.settings.seed, self.state.step,
                           self.loss_fn, self.view_loss)
        if not branch.all_finite_gradients():
            branch.clear_gradients()
            return
        branch.step(rates)
        branch.fold_average(self.settings.averaging)

    def step(self):
        """One step; raises ``_Stop`` when a guard ends the fit."""
        s, state = self.settings, self.state
        self._release()
        t0 = time.perf_counter()
        changed = False
        for fp in self.problem.fitted:
            level = level_for(self.progress(), fp.levels) if fp.kind == "map" else 0
            if level != self.latents.levels[fp.key]:
                self.latents.set_level(fp, level)
                if self.decayed is not None:
                    self.decayed.set_level(fp, level)
                self.best[fp.key] = self.latents.snapshot()[fp.key]
                state.level_changes.append({"step": state.step, "t": round(state.elapsed, 3), "name": fp.name,
                                            "resolution": fp.levels[level]})
                changed = True
        if changed:  # the new shapes' kernels compile off the clock (see the module docstring)
            spent = time.perf_counter() - t0
            # Frozen, two: Dr.Jit records a new level again at its first replay (its dry run needs sizes the
            # first recording did not know); traced, the first trace fills the kernel cache.
            self.warm_up(attempts=2 if self.view_loss.frozen else 1)
            t0 = time.perf_counter() - spent
        lr = s.lr * schedule(s.schedule, self.progress(), s.final_lr_fraction) * state.lr_scale
        views = step_views(s.seed, state.step, len(self.problem.sensors), s.views_per_step)
        shares = render_view_losses(self.problem, self.latents, views, s.spp, s.seed, state.step, self.loss_fn,
                                    self.view_loss)
        if self.grad_hook is not None:
            self._apply_hook()
        dr.eval(shares)
        shares = [float(share[0]) for share in shares]
        total = sum(shares)
        if not (math.isfinite(total) and self.latents.all_finite_gradients()):
            self.latents.clear_gradients()
            self._skip()
            state.elapsed += time.perf_counter() - t0
            return
        rates = {fp.key: lr if fp.kind == "map" else lr * s.constant_lr / s.lr for fp in self.problem.fitted}
        self.latents.step(rates)
        self.latents.fold_average(s.averaging)
        if self.decayed is not None:
            self._step_decayed(views, rates)
        dr.sync_thread()
        state.elapsed += time.perf_counter() - t0
        state.step += 1
        state.consecutive = 0
        self._record(lr, total, views, [share * len(views) for share in shares])

    def warm_up(self, attempts: int = 1) -> float | None:
        """Throw-away steps at the current shapes (gradients dropped, nothing moved): they trace and compile the
        step's kernels (or record its frozen body), so that the steps the clock counts only run them. Returns the
        last attempt's seconds (the second of two is a compiled step's pace)."""
        if not self.problem.sensors:
            return None
        views = step_views(self.settings.seed, 0, len(self.problem.sensors), self.settings.views_per_step)
        seconds = None
        for attempt in range(attempts):
            t0 = time.perf_counter()
            render_loss(self.problem, self.latents, views, self.settings.spp, self.settings.seed + 999_983 + attempt,
                        0, self.loss_fn, self.view_loss)
            self.latents.clear_gradients()
            dr.sync_thread()
            seconds = time.perf_counter() - t0
            self.compile_seconds += seconds
        return seconds

    def _record(self, lr: float, total: float, views: list, view_losses: list):
        """The step's history entry (its loss, and the loss relative to its views' first ones, which the
        divergence guard reads), then the guard."""
        state = self.state
        entry = {"step": state.step, "t": round(state.elapsed, 4), "loss": total, "lr": lr}
        relative = state.relative_loss(views, view_losses)
        if relative is not None:
            entry["relative_loss"] = relative
        if state.step % METRICS_EVERY == 0 or state.step == 1:
            entry["map_error"] = self.problem.map_errors(self.answers())
        state.history.append(entry)
        state.compact(recent=2 * MEDIAN_WINDOW)  # flat memory over long fits (docs/performance.md)
        self._guard_divergence()

    def _apply_hook(self):
        """A test hook on the latent gradients (numpy in and out; off the hot path)."""
        grads = {key: np.asarray(dr.grad(self.latents.latent(key)).numpy()) for key in self.latents.fitted}
        grads = self.grad_hook(self.state.step, grads)
        for key, g in grads.items():
            value = self.latents.latent(key)
            dr.set_grad(value, type(value)(np.ascontiguousarray(g, np.float32)))

    def _skip(self):
        state, s = self.state, self.settings
        state.skipped += 1
        state.consecutive += 1
        state.lr_scale *= s.nan_lr_factor
        state.skipped_at.append(state.step)
        state.step += 1
        if state.consecutive >= s.max_skipped:
            raise _Stop("diverged", f"stopped at step {state.step - 1}: {state.consecutive} steps in a row had a "
                                    f"non-finite loss or gradient; the best maps (step {state.best_step}) are kept")

    def _guard_divergence(self):
        """Stop a fit whose relative loss (each view's loss over its first: ``FitState.relative_loss``) has a
        running median ``divergence_factor`` times its smallest. Not the loss itself: with one view a step its
        running median swung 19x with the views drawn alone, and stopped healthy fits (docs/performance.md)."""
        state = self.state
        recent = [h["relative_loss"] for h in state.history[-2 * MEDIAN_WINDOW:] if "relative_loss" in h]
        recent = recent[-MEDIAN_WINDOW:]
        if len(recent) < MEDIAN_WINDOW:
            return
        median = float(np.median(recent))
        if state.best_median is None or median < state.best_median:
            state.best_median, state.best_step = median, state.step
            self.best = self.latents.snapshot()
        elif len(state.history) >= 2 * MEDIAN_WINDOW and median > self.settings.divergence_factor * state.best_median:
            raise _Stop("diverged", f"stopped at step {state.step}: the running median of the loss relative to "
                                    f"each view's first ({median:.3g}) grew past "
                                    f"{self.settings.divergence_factor:g}x its smallest ({state.best_median:.3g});"
                                    f" the best maps (step {state.best_step}) are kept")

    def keep_best(self):
        self.latents.restore(self.best)

    def held_out(self):
        """Held-out loss of the current answer (fixed seeds), recorded in the history for the chart."""
        if not self.problem.held_sensors or not self.state.history:
            return
        self.problem.put_physical(self.answers())
        self.state.history[-1]["held_out_loss"] = self.problem.held_out_loss(self.loss_fn)

    # -------------------------------------------------------------- the report
    def report(self, status: str, message: str, final: bool, held_psnr: dict, config_print: dict) -> dict:
        state, answers = self.state, self.answers()
        warnings = ([self.analysis_error] if self.analysis_error else []) + list(self.analysis_notes)
        if self.colour_start and self.colour_start.get("skipped"):
            warnings.append(self.colour_start["skipped"])
        errors = self.problem.map_errors(answers)
        resolved = self.problem.map_errors(answers, resolved=True)
        per = {}
        for fp in self.problem.fitted:
            entry = {"key": fp.key, "kind": fp.kind, "range": [fp.mapping.lo, fp.mapping.hi],
                     "mapping": fp.mapping.name, "seen_fraction": fp.seen_fraction,
                     "offset_invariant": fp.offset_invariant}
            if fp.kind == "map":
                entry.update(ladder=fp.levels, resolution=list(np.shape(answers[fp.key])[:2]),
                             metric_resolution=list(fp.metric_shape), texture_resolution=list(fp.full_shape[:2]),
                             uv_islands=1 if fp.islands is None else fp.islands.count)
            else:
                entry["value"] = answers[fp.key].tolist()
            if fp.name in errors:
                entry["rmse_seen"] = errors[fp.name]
                entry["rmse_initial"] = state.initial_error.get(fp.name)
            if fp.name in resolved:
                entry.update(rmse_resolved=resolved[fp.name], resolved_fraction=fp.resolved_fraction)
            if fp.key in self.sigma:
                entry.update(summarise(self.problem, fp, answers[fp.key], self.sigma[fp.key],
                                       self.sigma_terms.get(fp.key)))
                entry.update(self.selection.get(fp.name, {}))
                if fp.key in self.inflation:
                    entry["coupling_inflation_median"] = self.inflation[fp.key]
                if fp.key in self.correlation:
                    entry["neighbour_correlation_median"] = self.correlation[fp.key]
                if fp.key in self.noise_factor:
                    entry["noise_factor"] = self.noise_factor[fp.key]
                    if entry["noise_factor"] is None:
                        entry["noise_factor_note"] = NOISE_FACTOR_UNMEASURED
                if fp.key in self.whole_coupling:
                    entry["whole_coupling_factor"] = self.whole_coupling[fp.key]
                if fp.key in self.relative_coupling:
                    entry["relative_coupling_factor"] = self.relative_coupling[fp.key]
                if fp.key in self.texel_coupling:
                    entry["texel_coupling_factor"] = self.texel_coupling[fp.key]
                if fp.name in self.release:
                    entry["release"] = dict(self.release[fp.name], at_step=state.released_at)
                if fp.name in self.polish:
                    entry["polish"] = self.polish[fp.name]
                warning = warning_for(fp, entry)
                if warning:
                    warnings.append(warning)
            per[fp.name] = entry
        return {"status": status, "message": message, "final": final, "seconds": state.elapsed,
                "iterations": state.step, "skipped_steps": state.skipped, "skipped_at": state.skipped_at,
                "lr_scale": state.lr_scale, "best_step": state.best_step,
                "step": "frozen" if self.view_loss.frozen else "traced", "views": len(self.problem.sensors),
                "held_out_views": len(self.problem.held_sensors), "held_out_psnr": held_psnr, "params": per,
                "level_changes": state.level_changes, "warnings": warnings,
                "analysis_seconds": self.analysis_seconds, "analysis_stages": self.analysis_stages,
                "analysis_error": self.analysis_error,
                "compile_seconds": self.compile_seconds,
                "colour_start": self.colour_start,
                "machine": f"{os.cpu_count()}-core CPU, {mi.variant()}",
                "config": config_print, "history": thinned(state.history)}


def fit(config: FitConfig, out_dir=None, resume: bool = False, *, overwrite: bool = False, hooks=(),
        grad_hook=None, stop_after: int | None = None) -> FitResult:
    """Fit the configured parameters; see the module docstring.

    ``out_dir``: where outputs and checkpoints go (None: nothing written, no resume); a folder holding another
    fit's checkpoint needs ``resume`` or ``overwrite``. ``hooks``: callables ``hook(run)`` after every step
    (extensions and ablations: benchmarks/ablations.py). ``grad_hook(step, grads) -> grads``: a test hook on the
    latent gradients. ``stop_after``: behave as if interrupted (Ctrl-C) after this many steps of this call.
    """
    # An earlier fit's garbage in this process is freed now, not by the cyclic collector inside one of this fit's
    # symbolic loops or recordings (fitting/step.py, fitting/colour_start.py: both were seen to fail that way).
    gc.collect()
    folder = OutputFolder(out_dir, resume, overwrite) if out_dir is not None else None
    writer = _Writer(folder, fingerprint(config))
    with writer:
        if resume:
            run = _restored(config, folder, grad_hook)
        else:
            run = FitRun(Problem.build(config), grad_hook)
            run.start()
            writer.targets(run.problem)
        _compile(run, folder)
        bar = writer.progress_bar(run)
        status, message, steps = "completed", "", 0
        try:
            while not run.done():
                if stop_after is not None and steps >= stop_after:
                    raise KeyboardInterrupt
                run.step()
                steps += 1
                for hook in hooks:
                    hook(run)
                bar.update(run)
                if run.state.step % config.fit.checkpoint_every == 0:
                    run.held_out()
                    with _deferred_interrupt(reraise=True):
                        writer.save(run, "running", "")
        except _Stop as stop:
            status, message = stop.status, stop.message
        except KeyboardInterrupt:
            status, message = _interrupted(run, folder)
        except Exception as error:  # noqa: BLE001  (a failure late in a run must not lose what it computed)
            if _wrapped_interrupt(error):
                status, message = _interrupted(run, folder)
            else:
                status, message = "failed", _failure(error, run, folder)
        finally:
            bar.close()
        if status in ("diverged", "failed") or not all(np.all(np.isfinite(a)) for a in run.answers().values()):
            run.keep_best()
        with _deferred_interrupt():  # a second Ctrl-C must not tear the final checkpoint and report
            report = writer.finish(run, status, message)
        run.view_loss.release()  # frozen recordings die here, not inside a later fit's frozen call (step.py)
    answers = run.answers()
    return FitResult(status, message, {fp.name: answers[fp.key] for fp in run.problem.fitted},
                     report, folder.path if folder else None, run.problem.fitted)


def open_fit(config: FitConfig, out_dir) -> FitRun:
    """The fit in ``out_dir`` as its checkpoint left it, without a step or its analysis: its problem built on the
    targets it saved (nothing rendered for them), its latents, optimiser state and step restored. For studies of a
    finished fit (``run.answers()``, ``run.released_estimates()``, ``run.problem``); nothing is written. The same
    checks as a resume: ``FitError`` naming the folder where it holds no checkpoint, or one of another ``config``
    (only the budget may differ) or of other targets."""
    return _restored(config, OutputFolder(out_dir, resume=True))


def _restored(config: FitConfig, folder: OutputFolder, grad_hook=None) -> FitRun:
    """The ``FitRun`` of ``folder``'s checkpoint, checked against ``config`` and the targets it saved (a resume's
    start, and ``open_fit``'s)."""
    meta, arrays = _Writer(folder, fingerprint(config)).read_checkpoint(config)
    run = FitRun(Problem.build(config, cached_targets=folder.read_targets(*meta["target_counts"])), grad_hook)
    if meta["targets"] != run.problem.digest:
        raise FitError(f"{folder.path}: the targets differ from those the checkpoint was made with; "
                       "start again without --resume")
    run.restore(meta, arrays, folder.checkpoint_dir / CHECKPOINT_NAME)
    return run


def _interrupted(run: FitRun, folder) -> tuple[str, str]:
    run.state.interruptions += 1
    return "interrupted", (f"interrupted at step {run.state.step}; the checkpoint is saved"
                           + (f" in {folder.checkpoint_dir}; continue with --resume" if folder else ""))


def _failure(error: BaseException, run: FitRun, folder) -> str:
    """The one-line message of a run that failed late, its traceback kept in ``errors.log``."""
    message = (f"failed at step {run.state.step} ({type(error).__name__}: {_first_line(error)}); the best maps "
               f"(step {run.state.best_step}) are kept")
    if folder:
        message += _log_traceback(folder, message)
    return message


def _wrapped_interrupt(error: BaseException) -> bool:
    """Dr.Jit re-raises a Ctrl-C inside its loops and recordings as a RuntimeError naming it."""
    return "KeyboardInterrupt" in str(error)


def _first_line(error: BaseException) -> str:
    return (" ".join(str(error).split()) or type(error).__name__)[:300]


def _log_traceback(folder, message: str) -> str:
    """Append the exception being handled to the folder's ``errors.log``; the clause that says where it is."""
    import traceback

    with open(folder.path / "errors.log", "a") as log:
        log.write(f"{message}\n{traceback.format_exc()}\n")
    return f"; details in {folder.path / 'errors.log'}"


class _deferred_interrupt:
    """Hold Ctrl-C until a block of writes is done (main thread only: signals go there); ``reraise`` raises it
    afterwards, otherwise it is dropped (the fit is ending anyway)."""

    def __init__(self, reraise: bool = False):
        self.reraise, self.caught, self.previous = reraise, False, None

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGINT, self._hold)
        return self

    def _hold(self, signum, frame):
        self.caught = True

    def __exit__(self, kind, value, tb):
        import signal

        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)
        if self.caught and self.reraise and kind is None:
            raise KeyboardInterrupt
        return False


def _compile(run: FitRun, folder):
    """Trace and compile the step's kernels before the clock starts; the second throw-away step, compiled, gives
    the pace the progress bar plans with. A failure here (Dr.Jit refusing a kernel, memory running out) comes before
    any step, so there is no answer to keep: it becomes one line (a ``FitError``) with the traceback in
    ``errors.log``, and a resumed fit's checkpoint stays as it was."""
    try:
        run.step_seconds = run.warm_up(attempts=2)
    except (KeyboardInterrupt, FitError):
        raise
    except Exception as error:  # noqa: BLE001  (turned into one line; the traceback goes to errors.log)
        if _wrapped_interrupt(error):
            raise KeyboardInterrupt from error
        message = (f"the first step failed while its kernels compiled ({type(error).__name__}: "
                   f"{_first_line(error)}); nothing was fitted")
        if folder:
            message = f"{folder.path}: {message}" + _log_traceback(folder, message)
        raise FitError(message) from error


class _Writer:
    """What a fit writes, when (nothing before the fit can start; all of it atomically)."""

    def __init__(self, folder: OutputFolder | None, config_print: dict):
        self.folder, self.config_print = folder, config_print
        self.out = folder.path if folder else None

    def __enter__(self):
        if self.folder:
            self.folder.lock()
        return self

    def __exit__(self, *exc):
        if self.folder:
            self.folder.unlock()

    def read_checkpoint(self, config):
        meta, arrays = read_checkpoint(self.folder.checkpoint_dir)
        if meta["config"] != self.config_print:
            old, new = meta["config"], self.config_print
            changed = sorted(f"{t}.{k}" for t in ("scene", "target", "fit")
                             for k in set(old.get(t, {})) | set(new.get(t, {}))
                             if old.get(t, {}).get(k) != new.get(t, {}).get(k))
            raise FitError(f"{self.out}: the config changed since the checkpoint ({', '.join(changed) or '?'}); "
                           "resume needs the same config (only iterations/seconds may change)")
        meta.setdefault("target_counts", [config.target.views, config.target.held_out])
        return meta, arrays

    def targets(self, problem):
        if self.folder:
            self.folder.write_targets(problem)

    def progress_bar(self, run):
        from .progress import Progress

        return Progress(run)

    def save(self, run: FitRun, status: str, message: str):
        if not self.folder:
            return
        meta, arrays = run.checkpoint(self.config_print)
        meta["target_counts"] = [len(run.problem.targets), len(run.problem.held_targets)]
        write_checkpoint(self.folder.checkpoint_dir, meta, arrays)
        self.outputs(run, run.report(status, message, False, {}, self.config_print))

    def outputs(self, run: FitRun, report: dict):
        answers = run.answers()
        for fp in run.problem.fitted:
            if np.all(np.isfinite(answers[fp.key])):
                write_map(self.out / "maps", fp, answers[fp.key])
                write_truth_and_error(self.out, fp, answers[fp.key])
            if fp.key in run.sigma:
                write_uncertainty(self.out / "uncertainty", fp, run.sigma[fp.key])
        write_coverage(self.out, run.problem.fitted)
        write_json(self.out / "report.json", report)
        loss_chart(self.out / "loss.png", run.state.history, run.state.level_changes,
                   title=", ".join(fp.name for fp in run.problem.fitted))
        write_index(self.out, report)

    def fitted_model(self, run: FitRun) -> dict | None:
        """``fitted.glb``: the input glTF model with the answer in its materials, for other tools. A model part
        the format cannot carry is reported (one line in the report), and the fit's own outputs stand."""
        config = run.problem.config
        if not config.scene.gltf:
            return None
        from scenes import export_fitted_gltf
        from scenes.errors import AssetError

        answers = {fp.key: (answer if fp.kind == "map" else answer.ravel()[0] if answer.size == 1 else answer)
                   for fp, answer in ((fp, run.answers()[fp.key]) for fp in run.problem.fitted)}
        try:
            path = export_fitted_gltf(config.resolve_path(config.scene.gltf), self.out / "fitted.glb", answers,
                                      config.scene.options)
        except AssetError as error:
            return {"file": None, "problem": str(error)}
        return {"file": path.name}

    def finish(self, run: FitRun, status: str, message: str) -> dict:
        held_psnr = {}
        if status != "interrupted":
            if not run.settings.analysis:
                run.analysis_notes = [ANALYSIS_OFF]
            else:
                try:
                    run.analyse()
                except Exception as error:  # noqa: BLE001  (the fit's own answer stands; say what is missing)
                    run.final = None
                    run.analysis_error = f"the uncertainty and model selection failed ({type(error).__name__}: " \
                                         f"{' '.join(str(error).split())[:200]}); the maps are the fit's estimates"
                    if self.folder:  # a failure here is the code's, not the user's: keep where it happened
                        run.analysis_error += _log_traceback(self.folder, run.analysis_error)
            run.problem.put_physical(run.answers())
            spp = max(4, min(run.problem.config.target.spp, 32))
            for i, sensor in enumerate(run.problem.held_sensors):
                held_psnr[f"held_{i:03d}"] = psnr(run.problem.render(sensor, spp, 777 + i),
                                                  run.problem.held_targets[i])
            if self.folder:
                write_side_by_side(self.out / "renders", run.problem)
        report = run.report(status, message, status != "interrupted", held_psnr, self.config_print)
        if self.folder and status != "interrupted":
            report["fitted_model"] = self.fitted_model(run)
        if self.folder:
            meta, arrays = run.checkpoint(self.config_print)
            meta["target_counts"] = [len(run.problem.targets), len(run.problem.held_targets)]
            write_checkpoint(self.folder.checkpoint_dir, meta, arrays)
            self.outputs(run, report)
        return report


__all__ = ["fit", "open_fit", "FitResult", "FitError", "FitRun", "schedule", "fingerprint"]
