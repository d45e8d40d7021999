"""The detail decay released for the end of the fit, and each map's version chosen by the views.

The decay (``fit.detail_decay``, ``Latents.shrink_detail``) stops the walk of texels the views do not pull, but
it pulls as hard on detail whose evidence is weak texel by texel and strong together: the course's metalness
pattern kept 0.202 of error with it against 0.119 without (docs/fitting.md, "The decay takes detail the views do
see"). To a texel's own gradient the two look alike; to the renders they do not. So for the last
``fit.detail_release`` of the budget (the default: a quarter; 0: never) the fit runs as two branches: the
*released* one, the fit's own latents with the decay off, where at the schedule's lowest rates a walk is slow and
a pulled detail grows back; and the *decayed* one, a copy of the latents (Adam's moments and averages too) taken
at the release that goes on with the decay, on the very views and seeds of the released one. Each step of that
share renders both, so at equal steps the decayed branch's map is the map of the fit never released
(tests/fitting/test_release.py), and at equal seconds that share makes half the steps. Both are in the
checkpoint (``decayed::`` arrays): a resume after the release equals the uninterrupted fit.

After the last step the judge of the model selection (``fitting.select.HeldOutJudge``: every view at common
random numbers, the held-out ones included) starts from every map decayed and gives each map in turn its
released version where that renders better by two standard errors and ``RELEASE_MARGIN`` (5 %) of the loss: on
a tie the decayed map stays, the one with less detail than the views have shown (renders cannot referee a small
trade between maps: a released map that renders 1-2 % better was measured further from its truth). With
``fit.analysis = false`` nothing chooses and the maps are the released ones; a later ``--resume`` with the
analysis on chooses.

Where the version kept does not render better than the other by ``select.TOLD_APART`` standard errors (the decayed
map kept on a tie, or beaten by less than the margin), the views have not told the two apart, and the other is
as good an answer: ``other_versions`` hands it to the model selection, which widens the map's sigma by their
difference as it does for any candidate it could not tell apart (``select.widen_for_ambiguity``), or, where a model
built from the map is chosen, its sigma by that model's difference from the same model built from the other version
(``select.same_model_of``). Measured on the WaterBottle fits (docs/fitting.md, "The release's other version, not
told apart", "A model built from the map carries the release's other version too").

Measured (docs/fitting.md, "The decay released for the end"). A first version kept only the decayed maps of the
release's moment, not a branch carried to the end: the metalness sphere went 0.202 -> 0.115 at 120 s, but in a
short fit the maps kept aside were less converged than the decayed fit's end would have been (a 40-step
roughness map: 0.078 with the decay to the end, 0.233 released at a quarter); the branch is that fix. With it,
on thirteen corpus cases at equal renders, the views took the released map on the metalness sphere and its joint
fit only (0.202 -> 0.114, 0.196 -> 0.113) and kept the decayed one elsewhere, where the released one rendered
within 1.2 % of it; then on the corpus's seven other cases, and it became the default (docs/fitting.md, "The
release made the default").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import select
from .select import OVERRULE_MARGIN, HeldOutJudge, fitted_degrees_of_freedom

#: The released version of a map replaces its decayed one where its loss is lower by this share of the loss (and
#: by two standard errors): the margin by which the views overrule a parameter's start (``select.OVERRULE_MARGIN``),
#: the decayed map being the answer with the less detail. Measured first at the flips' 1 %: the judge then took
#: WaterBottle's released roughness (1.2 % better) and ``bump_joint``'s released reflectance (1.7 %), both further
#: from their truth (docs/fitting.md, "The decay released for the end").
RELEASE_MARGIN = OVERRULE_MARGIN
#: The version of a map not kept widens its sigma where the views did not tell it apart (read at each analysis, so
#: that a reanalysis can turn it off).
OTHER_VERSION_AMBIGUITY = True


@dataclass
class OtherVersion:
    """A map's version the release did not keep: its ``answer`` (physical), its loss and the kept one's (one
    configuration apart), the standard error of their difference, and which it is (``version``: "released" or
    "decayed")."""

    answer: np.ndarray
    loss: float
    kept_loss: float
    error: float
    version: str

    @property
    def label(self) -> str:
        """How the report names it among the candidates not told apart (``not_told_apart``)."""
        return f"map: {self.version}"


def choose_released(problem, released: dict, decayed: dict, spp: int) -> tuple[dict, dict]:
    """(answers {key: physical}, record {name: {...}}): each map of ``decayed`` {key: physical} at its decayed
    version unless its ``released`` one renders better (module docstring); parameters without a decayed version
    keep their released answer. The scene is left as the last trial put it (the analysis puts its answers next)."""
    judge = HeldOutJudge(problem, spp, unbiased=select.UNBIASED_SELECTION)
    chosen = dict(released, **{key: value for key, value in decayed.items() if key in released})
    # Either version of a map has the same texels: one charge for the degrees of freedom serves every trial.
    dof = fitted_degrees_of_freedom(problem, chosen)
    best = judge.residuals(chosen)
    best_loss = judge.loss(best, dof)
    record = {}
    for fp in problem.fitted:
        if fp.key not in decayed or fp.key not in released:
            continue
        trial = dict(chosen, **{fp.key: released[fp.key]})
        squared = judge.residuals(trial)
        loss = judge.loss(squared, dof)
        error = judge.standard_error(squared, best)
        kept = best_loss - loss > max(2.0 * error, RELEASE_MARGIN * best_loss)
        record[fp.name] = {"kept": "released" if kept else "decayed", "loss_released": loss,
                           "loss_decayed": best_loss, "standard_error": error}
        if kept:
            chosen, best, best_loss = trial, squared, loss
    return chosen, record


def other_versions(problem, released: dict, decayed: dict, record: dict) -> dict:
    """{key: OtherVersion} of each map whose version not kept (``record``, from ``choose_released``) the views
    did not tell apart from the kept one: its loss within ``select.TOLD_APART`` standard errors of the kept one's,
    or below it. Empty where ``OTHER_VERSION_AMBIGUITY`` is off."""
    if not OTHER_VERSION_AMBIGUITY:
        return {}
    found = {}
    for fp in problem.fitted:
        entry = record.get(fp.name)
        if entry is None or fp.key not in released or fp.key not in decayed:
            continue
        kept_decayed = entry["kept"] == "decayed"
        loss, kept_loss = ((entry["loss_released"], entry["loss_decayed"]) if kept_decayed else
                           (entry["loss_decayed"], entry["loss_released"]))
        if loss - kept_loss > select.TOLD_APART * entry["standard_error"]:
            continue
        other = released[fp.key] if kept_decayed else decayed[fp.key]
        found[fp.key] = OtherVersion(np.asarray(other, np.float64), loss, kept_loss, entry["standard_error"],
                                     "released" if kept_decayed else "decayed")
    return found


__all__ = ["choose_released", "other_versions", "OtherVersion", "RELEASE_MARGIN", "OTHER_VERSION_AMBIGUITY"]
