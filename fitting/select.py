"""Model selection: the simplest model the views support, per parameter, and doing no harm.

After a fit, each map has these candidate answers, from the most degrees of freedom to the fewest:

- ``map``: the fitted map as it is;
- ``shared``: the map with each texel combined with its region's constant by their variances
  (``fitting.regions.shared_map``): texels no view resolves take the value of the resolved texels of their
  region instead of staying near the start. (Measured and left: pulling texels towards the *start* by
  their share of prior information raised the held-out loss of a 16² stripes fit from 0.0022 to 0.0083:
  texels that no pixel hits directly still learn through their bilinear neighbours, which the diagonal
  curvature misses; the judge below rejects sharing where the same happens);
- ``map`` at a coarser ladder level (``fitting.coarse``): the fitted map brought down to one of the ladder's
  coarser levels and back, charged for the coarse level's texels only: where the views support no more than
  that, the finest level's extra texels were spent on noise;
- ``regions``: one constant per region of a partition the scene offers (``fitting.regions.partitions``:
  base-colour clusters in Oklab, UV islands), each a candidate;
- ``constant``: one value per channel, the information-weighted mean of the map's texels (what a constant
  model's fit converges to where the problem is locally linear);
- ``held``: the start value (the views say nothing that improves on it).

A parameter fitted as a constant has the last two, and between them, where a channel of its value lies within
``END_SIGMAS`` sigma of an end of its range, that value with the channel on the end, held there
(``at_range_end``): the sigmoid that keeps a fitted value inside its range never reaches the end itself, where
an asset's factors often lie (glTF's default roughness is 1; a dielectric's metallic is 0).

The candidates are judged on every view (the fitted ones charged for each degree of freedom, the held-out ones as
they are: ``HeldOutJudge``), rendered at common random numbers so that the difference between two candidates is
not render noise. Starting from every parameter as a map, each parameter's candidates are tried in turn, the
others held at their current choice, and a candidate replaces the current choice when its loss is not larger (a
simpler candidate wins a tie). The standard error of each difference is reported beside it (tiles of pixels,
``TILE``). Candidates within ``TOLD_APART`` standard errors of the chosen one are ones the views do not tell apart
from it: how far their answers are from the chosen one goes into its sigma (``widen_for_ambiguity``), and the
report names them. A parameter whose one-value sigma is most of its range's spread has no evidence in the views
and is held at its start (``NO_EVIDENCE``), unless the views prefer the fitted value to the start by more than two
standard errors and ``OVERRULE_MARGIN`` of the loss. So is a relief (a height, a normal map) fitted beside other
maps of its surface (``relief_partners``): an albedo under it can absorb its shading, which no sigma of the
analysis sees. The report gives, per parameter, the model chosen, the regions it uses, and every candidate's loss.
After the refit, every parameter's choice is judged against its start once more, the others as chosen, and the
start is kept where the views do not prefer the choice by more than ``START_SIGMAS`` standard errors (do no harm:
``StartCheck``). Once chosen and refitted, a map answered by regions or a constant keeps in its sigma only the
share of the map's detail around it that the views support (``fitting.detail``). Last, where a material's metallic
and base colour are both fitted, each region's other explanation (a metal for a dielectric whose base colour absorbs
the difference) is judged too (``fitting.flips``).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import detail as detail_support
from . import coarse as coarse_levels
from .coarse import coarser_map, coarser_shapes, resolution_variance
from .flips import try_flips
from .params import surface_of
from .progress import no_stages
from .refine import refit
from .regions import fit_regions, partitions, region_sigmas, region_values, shared_map
from .resample import resize
from .uncertainty import tile_sums

#: Pixels per side of the tiles whose sums give the standard error of a difference (``HeldOutJudge``).
TILE = 8
#: The seed offset of an unbiased judge's second render of each view (``HeldOutJudge(unbiased=True)``).
UNBIASED_SEEDS = 50_000
#: Whether the model selection's judge (and the release's, ``fitting.release``) is the unbiased one (read at each
#: selection, so that a reanalysis can compare the two on the same fits). Off: measured on nine corpus fits, it chose
#: worse (its loss is about a third of the squared one, so every margin stated as a share of the loss tightens) and
#: widened sigmas more (docs/fitting.md, "The unbiased judge in the model selection, measured").
UNBIASED_SELECTION = False
#: A parameter whose single value's sigma is at least this share of the prior's spread has no evidence in the
#: views (they add less than half the information the range itself gives): it is held at its start.
NO_EVIDENCE = 0.7
#: The views overrule ``NO_EVIDENCE`` when the start's loss is above the fit's by this share and ``START_SIGMAS``
#: standard errors.
OVERRULE_MARGIN = 0.05
#: A parameter leaves its start only where the views prefer its chosen model to the start by more than this many
#: standard errors of the difference (``START_CHECK``; the evidence a ``NO_EVIDENCE`` parameter needs, without the
#: margin, which a relief's few per cent of the loss would fail where its standard errors are tiny).
START_SIGMAS = 2.0
#: Whether every parameter's final choice is judged against its start once more, after the refit, and the start
#: kept where the views do not prefer the choice by ``START_SIGMAS`` (``StartCheck``; read at each selection, so
#: that a reanalysis can turn it off).
START_CHECK = True
#: Whether a relief fitted beside other maps of its surface is judged as one without evidence (``relief_partners``;
#: read at each selection, so that a reanalysis can turn it off).
RELIEF_PARTNERS = True
#: A fitted constant's channel within this many sigma of an end of its range is also offered on that end
#: (``at_range_end``), under the label ``AT_END``.
END_SIGMAS = 2.0
AT_END = "on its range's end"
#: Candidates whose loss is within this many standard errors of the chosen one's are *not told apart* by the views:
#: their answers' differences from the chosen answer go into its sigma (see ``widen_for_ambiguity``).
TOLD_APART = 1.0


def information_weighted_constant(answer: np.ndarray, sigma: np.ndarray, channels: int) -> np.ndarray:
    a = np.asarray(answer, np.float64).reshape(-1, channels)
    w = 1.0 / np.maximum(np.asarray(sigma, np.float64).reshape(-1, channels), 1e-9) ** 2
    return (w * a).sum(axis=0) / w.sum(axis=0)


def relief_partners(problem, fp) -> list:
    """The other fitted maps of a relief's surface (``fitting.params.surface_of``: a bump map's wrapped BSDF is of its
    surface), for a map declared to move only the shading normal (``Fittable.relief``: a height, a normal map); []
    for any other.

    Why a relief beside them has no evidence of its own: under lights that do not move, a diffuse albedo scaled by the
    inverse of a relief's shading renders as the relief does, texel by texel and channel by channel, so the two fitted
    together can settle on any relief. The analysis cannot see it: its coupling blocks move a cell's texels together,
    and a cell's heights moved together change no shading; on the course's bump plane under red, green and blue lights,
    even grouped as one material, the blocks inflate the height's variance by 1.001 (docs/fitting.md, "A relief beside
    the maps under it"). Measured there too: with the reflectance fitted beside it, a 33 x 64 height map rendered
    better than the flat start by 1.6-1.8 % of the loss (18-21 standard errors, two fits) and ended 0.296 off against
    the start's 0.233."""
    if not fp.relief or fp.kind != "map":
        return []
    keys = [q.key for q in problem.fitted]
    surface = surface_of(fp.key, keys)
    return [q for q in problem.fitted if q is not fp and q.kind == "map" and surface_of(q.key, keys) == surface]


def start_like(problem, fp, shape) -> np.ndarray:
    start = np.asarray(problem.start_value(fp), np.float64)
    if fp.kind == "constant" or start.ndim == 1:
        return np.broadcast_to(start.reshape(-1)[: fp.channels], shape).copy() if len(shape) > 1 else start
    return resize(start, shape[:2])


class HeldOutJudge:
    """Losses of candidate answers on every view, at common random numbers: the held-out views as they are, the
    fitted ones charged for each degree of freedom (Akaike's final prediction error, ``(n + k) / (n - k)``).

    Why both: held-out views alone can miss what a map explains (one held-out view that sees only one stripe
    of a two-stripe roughness preferred a constant, whose error was then above the start's); fitted views alone
    reward a map for explaining their noise, which the penalty takes back."""

    def __init__(self, problem, spp: int, seed: int = 5309, unbiased: bool = False):
        self.problem = problem
        self.unbiased = unbiased
        self.views = [(s, t, False) for s, t in zip(problem.sensors, problem.targets)] + \
                     [(s, t, True) for s, t in zip(problem.held_sensors, problem.held_targets)]
        self.spp, self.seed = spp, seed
        self.fitted_pixels = sum(np.asarray(t)[..., :3].size for _, t, held in self.views if not held)

    @property
    def description(self) -> str:
        held = sum(1 for *_, h in self.views if h)
        return f"{len(self.views) - held} fitted views (penalised per degree of freedom) and {held} held-out views"

    def residuals(self, answers: dict) -> list:
        """Squared residual images (H, W, 3), one per view, in the order of ``self.views``. ``unbiased``: the
        product of two independent renders' residuals instead, whose mean is the squared error of the render's
        expectation: a squared residual also holds the render's own variance, which changes with the parameters,
        so that even at common random numbers a difference counts it (measured: the Duck's roughness at 0.964
        against 0.988 judged 1.7e-6 worse at 32 spp and 3.6e-7 at 128, a difference that falls as 1 / spp; the
        product at 32 spp: 8.5e-7 better; ``benchmarks/judge_bias.py``)."""
        self.problem.put_physical(answers)
        out = []
        for i, (sensor, target, _) in enumerate(self.views):
            target = np.asarray(target)[..., :3]
            residual = self.problem.render(sensor, self.spp, self.seed + 101 * i)[..., :3] - target
            if self.unbiased:
                other = self.problem.render(sensor, self.spp, self.seed + 101 * i + UNBIASED_SEEDS)[..., :3] - target
                out.append(residual * other)
            else:
                out.append(residual * residual)
        return out

    def loss(self, squared: list, dof: int) -> float:
        n = self.fitted_pixels
        fitted = sum(float(q.sum()) for q, (_, _, held) in zip(squared, self.views) if not held)
        held = sum(float(q.sum()) for q, (_, _, h) in zip(squared, self.views) if h)
        count = sum(q.size for q in squared)
        return (fitted * (n + dof) / max(n - dof, 1) + held) / max(count, 1)

    @staticmethod
    def standard_error(a: list, b: list, tile: int = TILE) -> float:
        """The standard error of the mean difference of two candidates' squared residuals, from sums over
        ``tile`` x ``tile`` pixel tiles: neighbouring pixels' differences are correlated (a smooth change of
        a map changes a patch of pixels together), so a per-pixel spread would understate it."""
        sums, count = [], 0
        for qa, qb in zip(a, b):
            count += qa.size
            sums.append(tile_sums((qa - qb).sum(axis=-1)[..., None], tile).ravel())
        sums = np.concatenate(sums)
        if sums.size < 2:
            return 0.0
        return float(np.sqrt(sums.size * sums.var(ddof=1)) / max(count, 1))


def degrees_of_freedom(answer: np.ndarray, model: str, regions: int = 0) -> int:
    channels = int(np.shape(answer)[-1])
    return {"map": int(np.size(answer)), "shared": int(np.size(answer)), "regions": regions * channels,
            "constant": channels}.get(model, 0)


def fitted_degrees_of_freedom(problem, answers: dict) -> int:
    """The degrees of freedom of ``answers`` {key: physical} as fitted: every texel of a map, one value per channel of
    a constant (the charge of a judge's trials that keep each parameter's model, ``HeldOutJudge.loss``)."""
    return sum(degrees_of_freedom(np.asarray(answers[fp.key]), "map" if fp.kind == "map" else "constant")
               for fp in problem.fitted if fp.key in answers)


#: Candidates from the most to the fewest degrees of freedom: on equal losses the simpler one wins.
ORDER = ("map", "shared", "regions", "constant", "held")


@dataclass
class Candidate:
    """One model's answer for a parameter, its sigma, degrees of freedom and (regions) what it is built on."""

    model: str
    answer: np.ndarray
    sigma: np.ndarray | None
    dof: int
    detail: str = ""
    regions: object = None  # regions: the ``fitting.regions.RegionModel`` it came from
    resolution: tuple | None = None  # a map: the (h, w) of the ladder level it holds (a coarser one: fewer texels)
    #: {term: variance like ``sigma``}: what its sigma is made of (``fitting.uncertainty.SIGMA_TERMS``); None: not
    #: split (the shared map, whose sigma combines a texel's own and its region's)
    terms: dict | None = None

    @property
    def label(self) -> str:
        return f"{self.model}: {self.detail}" if self.detail else self.model


def at_range_end(answer, sigma, lo: float, hi: float) -> np.ndarray | None:
    """``answer`` with each channel that lies within ``END_SIGMAS`` sigma of an end of [lo, hi] put on that end, or
    None where no channel does. A sigmoid's answer only approaches an end (a glTF factor left at its default,
    roughness 1 or metallic 0, ends at 0.995 or 3e-5), so the value on the end is offered as a candidate of its own,
    held there (no degree of freedom), and the renders judge it like any other."""
    answer = np.asarray(answer, np.float64)
    sigma = np.broadcast_to(np.asarray(sigma, np.float64), answer.shape)
    # The nearer end: a value within reach of the farther one is within reach of it too.
    end = np.where(answer - lo <= hi - answer, lo, hi)
    snapped = np.where(np.abs(answer - end) <= END_SIGMAS * sigma, end, answer)
    if np.array_equal(snapped, answer):
        return None
    return snapped


def candidates_for(problem, fp, answer, sigma, answers: dict, constant_sigma, whole_variance=None,
                   terms=None, constant_terms=None, offered=None) -> list:
    """The candidates of one parameter, most complex first (see the module docstring). ``whole_variance``
    {key: (C,)}: the information's variance of the parameter moved as a whole, coupled with its material's
    others (``fitting.uncertainty``): the floor of its regions' variances (``fit_regions``). ``terms`` {term:
    variance like ``sigma``} and ``constant_terms`` {term: (C,)}: what the map's sigma and one value's sigma are
    made of (``fitting.uncertainty.Uncertainty.terms``), carried into each candidate's ``terms``. ``offered``
    [Partition]: the partitions its regions are built on (None: ``fitting.regions.partitions``)."""
    answer = np.asarray(answer, np.float64)
    start = start_like(problem, fp, answer.shape)
    prior = np.full(answer.shape, (fp.mapping.hi - fp.mapping.lo) / np.sqrt(12.0))
    held = Candidate("held", start, prior, 0, terms={"information": prior ** 2})  # what the views left: the prior
    if fp.kind != "map":
        fitted = Candidate("constant", answer, np.asarray(sigma, np.float64), fp.channels, terms=terms)
        at_end = at_range_end(answer, sigma, fp.mapping.lo, fp.mapping.hi)
        ends = [] if at_end is None else [replace(fitted, answer=at_end, dof=0, detail=AT_END)]
        return [fitted] + ends + [held]
    sigma = np.asarray(sigma, np.float64)
    lo, hi = fp.mapping.lo, fp.mapping.hi
    whole = None
    if whole_variance and fp.key in whole_variance:
        whole = np.asarray(whole_variance[fp.key], np.float64).ravel()[: fp.channels]
    coarser = []
    for shape in coarser_shapes([fp.shape_at(level) for level in range(len(fp.levels))], answer.shape):
        coarse, coarse_sigma, coarse_terms = coarser_map(answer, sigma, shape, lo, hi, fp.islands, whole)
        coarser.append(Candidate("map", coarse, coarse_sigma, shape[0] * shape[1] * fp.channels,
                                 f"{shape[0]}x{shape[1]}, coarser", resolution=shape, terms=coarse_terms))
    # The map as the answer: its sigma also holds what its grid leaves where the truth may hold a border
    # (``fitting.coarse.resolution_variance``, from the nearest coarser level's plain mean); the candidates built
    # from the map (shared, regions, a constant) weigh its texels by the views' sigma alone.
    fine_sigma, fine_terms = sigma, terms
    if coarser and coarse_levels.RESOLUTION_SHARE > 0:  # read here, so that a reanalysis can turn it off
        seen = None if fp.coverage is None else np.asarray(fp.coverage) > 0
        grid = resolution_variance(answer, coarser[0].resolution, fp.islands, seen)
        fine_sigma = widened_sigma(sigma ** 2 + grid, sigma ** 2, (hi - lo) ** 2 / 12.0)
        fine_terms = None if terms is None else dict(terms, resolution=grid)
    fine = Candidate("map", answer, fine_sigma, int(answer.size), resolution=tuple(answer.shape[:2]),
                     terms=fine_terms)
    if fp.offset_invariant:  # a constant height is the flat start itself, and regions of heights are steps
        return [fine] + coarser + [held]
    offered = partitions(problem, fp, answers) if offered is None else offered
    models = [fit_regions(partition, answer, sigma, lo, hi, whole) for partition in offered]
    regions = []
    for model in models:
        region_answer, region_sigma = model.as_map()
        regions.append(Candidate("regions", region_answer, region_sigma, model.partition.count * fp.channels,
                                 model.partition.name, model, terms=model.terms_map()))
    shared = []
    if models:
        # Sharing follows the partition whose constants leave the least unexplained spread in the texels.
        best = min(models, key=lambda m: float(np.sum(m.shares @ (m.sigma ** 2))))
        answer_shared, sigma_shared = shared_map(best, answer, sigma, lo, hi)
        shared = [Candidate("shared", answer_shared, sigma_shared, int(answer.size), best.partition.name)]
    found = [fine] + shared + coarser + regions
    const = information_weighted_constant(answer, sigma, fp.channels)
    const_sigma, const_terms = None, None
    if constant_sigma and fp.key in constant_sigma:
        # One value's sigma from the views, plus the spread of the map's resolved texels beyond their noise:
        # a constant answer for a truth that varies must not claim a constant's confidence (measured: a
        # roughness truth of 0.02-0.05 came out as a constant within 2 sigma at only 48 % of its texels).
        variance = np.asarray(constant_sigma[fp.key], np.float64).reshape(1, -1)[:, : fp.channels] ** 2
        whole = np.ones((answer.size // fp.channels, 1))
        one = region_sigmas(whole, answer, sigma, variance, lo, hi)[0]
        const_sigma = np.broadcast_to(one, answer.shape).copy()
        if constant_terms is not None:
            split = {name: np.ravel(value)[: fp.channels] for name, value in constant_terms.items()}
            split["model_spread"] = np.maximum(one ** 2 - variance[0], 0.0)
            const_terms = {name: np.broadcast_to(value, answer.shape).copy() for name, value in split.items()}
    found.append(Candidate("constant", np.broadcast_to(const, answer.shape).copy(), const_sigma, fp.channels,
                           terms=const_terms))
    return found + [held]


def select_models(problem, answers: dict, sigma: dict, spp: int, constant_sigma: dict | None = None,
                  value_sigma: dict | None = None, refit_with: dict | None = None,
                  whole_variance: dict | None = None, terms: dict | None = None,
                  constant_terms: dict | None = None, offered: dict | None = None,
                  other_versions: dict | None = None, begin=no_stages) -> tuple[dict, dict, dict, dict]:
    """(chosen answers {key: physical}, report {name: {"model", "evidence": {candidate: loss}, ...}},
    sigma {key: array} of the chosen answers, {key: {term: variance}} what those sigmas are made of).

    ``terms`` {key: {term: variance}} and ``constant_terms`` {key: {term: (C,)}}: what the maps' and one value's
    sigmas are made of (``fitting.uncertainty.Uncertainty``); the chosen answers' terms add "ambiguity", what the
    candidates not told apart and the flips' other explanations added to their sigma.

    ``sigma`` {key: array}: each texel's sigma of the map (weights the constants and regions built from it);
    ``constant_sigma`` {key: (C,)}: one value's sigma from the views' information alone (not how far the
    answer is from converged): where it is most of the prior's spread, the views carry no evidence and the
    parameter is held at its start; ``value_sigma`` {key: (C,)}: the sigma of a constant answer (defaults to
    ``constant_sigma``); ``refit_with`` {"loss_fn", "spp", "seed", "lr"}: refit the chosen models of few degrees
    of freedom on the fitted views (``fitting.refine``), kept where the judge finds them no worse. Last, each region
    of a metallic-roughness material has its other explanation judged (``fitting.flips``). ``offered`` {key:
    [Partition]}: the partitions of each map's regions (None: ``fitting.regions.partitions``). ``other_versions``
    {key: ``fitting.release.OtherVersion``}: a map's version the release did not keep, which the views did not tell
    apart from the kept one: where the map itself is chosen, it widens its sigma as a candidate not told apart
    does (its loss and standard error are the release's); where a model built from the map is chosen, the same
    model built from the other version does (``same_model_of``). ``begin(name)``: called
    as each part begins ("candidates", "refit", "start check", "detail check", "flips";
    ``fitting.progress.AnalysisStages.begin``)."""
    begin("candidates")
    value_sigma = value_sigma if value_sigma is not None else constant_sigma
    no_evidence, traded = {}, {}
    for fp in problem.fitted:
        # A parameter seen only through its differences (a height) has an invisible constant direction by
        # definition: it says nothing about the evidence for its relief.
        if constant_sigma is not None and fp.key in constant_sigma and not fp.offset_invariant:
            prior = (fp.mapping.hi - fp.mapping.lo) / np.sqrt(12.0)
            no_evidence[fp.key] = bool(np.min(constant_sigma[fp.key]) >= NO_EVIDENCE * prior)
        partners = relief_partners(problem, fp) if RELIEF_PARTNERS else []
        if partners:  # its shading may be any of theirs: the renders must prefer it decisively
            no_evidence[fp.key], traded[fp.key] = True, [q.name for q in partners]
    options = {fp.key: candidates_for(problem, fp, answers[fp.key], sigma[fp.key], answers, value_sigma,
                                      whole_variance, (terms or {}).get(fp.key), (constant_terms or {}).get(fp.key),
                                      (offered or {}).get(fp.key))
               for fp in problem.fitted}
    judge = HeldOutJudge(problem, spp, unbiased=UNBIASED_SELECTION)
    chosen = {fp.key: options[fp.key][0] for fp in problem.fitted}

    def current(choice):
        return {key: c.answer for key, c in choice.items()}

    def dof(choice):
        return sum(c.dof for c in choice.values())

    def judge_trial(trial):
        """(squared residuals, loss, standard error of its difference from the choice as it stands) of ``trial``."""
        squared = judge.residuals(current(trial))
        return squared, judge.loss(squared, dof(trial)), judge.standard_error(squared, best)

    best = judge.residuals(current(chosen))
    best_loss = judge.loss(best, dof(chosen))
    comparisons = []  # every judged difference, for ``widen_for_ambiguity``
    evidence = {fp.name: {chosen[fp.key].label: best_loss} for fp in problem.fitted}
    standard_errors = {fp.name: {} for fp in problem.fitted}
    overruled = set()
    for fp in problem.fitted:
        # Its incumbent's loss as the choice stands when its turn comes: the parameters judged before it may have
        # changed (a height held at its start leaves the reflectance map's loss another than at the outset).
        evidence[fp.name][chosen[fp.key].label] = best_loss
        for candidate in options[fp.key][1:]:
            trial = dict(chosen, **{fp.key: candidate})
            squared, loss, error = judge_trial(trial)
            evidence[fp.name][candidate.label] = loss
            standard_errors[fp.name][candidate.label] = error
            comparisons.append(Comparison(fp.key, candidate, loss, chosen[fp.key], best_loss, error, candidate.label))
            # Later candidates are simpler: an equal loss goes to them.
            if loss <= best_loss:
                chosen, best, best_loss = trial, squared, loss
        if no_evidence.get(fp.key) and chosen[fp.key].model != "held":
            # The curvature says the views barely constrain it; the renders get the last word: a fitted value
            # whose loss beats the start's by more than two standard errors is evidence (seen in a study: a
            # grey sphere's metallic held at 0.5 where the views preferred the fit's 0.0042 to 0.0121).
            # Two standard errors, and at least ``OVERRULE_MARGIN`` of the loss: at common random numbers the
            # standard error is tiny, and a renderer's own small bias must not count (the furnace's white
            # dielectric renders 0.6 % apart at roughness 0.5 and 0.52).
            held_loss = evidence[fp.name].get("held")
            margin = max(START_SIGMAS * standard_errors[fp.name].get("held", 0.0), OVERRULE_MARGIN * best_loss)
            if held_loss is not None and held_loss - best_loss > margin:
                no_evidence[fp.key] = False
                overruled.add(fp.key)
            else:
                chosen = dict(chosen, **{fp.key: options[fp.key][-1]})
                best = judge.residuals(current(chosen))
                best_loss = judge.loss(best, dof(chosen))
    begin("refit")
    refitted = set()
    refits = {}
    if refit_with is not None:
        # Each map's best model of few degrees of freedom (by the evidence above), refitted on the views, all
        # together; then each parameter in turn takes its refitted model where the judge finds it no worse.
        proposal = {}
        for fp in problem.fitted:
            few = [c for c in options[fp.key] if c.model in ("regions", "constant") and fp.kind == "map"]
            if few:
                proposal[fp.key] = min(few, key=lambda c: (evidence[fp.name][c.label], -ORDER.index(c.model)))
        found = refit(problem, proposal, **refit_with) if proposal else {}
        for fp in problem.fitted:
            if fp.key not in found:
                continue
            base = proposal[fp.key]
            candidate = replace(base, detail=(base.detail + ", " if base.detail else "") + "refitted",
                                answer=found[fp.key])
            if base.regions is not None:
                partition = base.regions.partition
                values = region_values(partition.labels, found[fp.key], partition.count)
                candidate = replace(candidate, regions=base.regions.with_values(values))
            refits[fp.key] = candidate
        # First all together (they were refitted together: one alone beside the others' unrefitted values
        # can lose where the set wins, as on the ``piecewise`` case), then each alone.
        names = {fp.key: fp.name for fp in problem.fitted}
        trials = ([dict(chosen, **refits)] if len(refits) > 1 else []) + \
                 [dict(chosen, **{key: c}) for key, c in refits.items()]
        for trial in trials:
            keys = [k for k in refits if trial[k] is refits[k] and chosen[k] is not refits[k]]
            if not keys:
                continue
            squared, loss, error = judge_trial(trial)
            suffix = "" if len(keys) == 1 else " (with " + ", ".join(names[k] for k in keys) + ")"
            for key in keys:
                evidence[names[key]][refits[key].label + suffix] = loss
                standard_errors[names[key]][refits[key].label + suffix] = error
                comparisons.append(Comparison(key, refits[key], loss, chosen[key], best_loss, error,
                                              refits[key].label + suffix))
            if loss <= best_loss:
                chosen, best, best_loss = trial, squared, loss
                refitted.update(keys)
    start_checks = {}
    if START_CHECK:  # read here, so that a reanalysis can turn it off
        begin("start check")
        for fp in problem.fitted:
            if chosen[fp.key].model == "held":
                continue
            held = options[fp.key][-1]
            trial = dict(chosen, **{fp.key: held})
            squared, loss, error = judge_trial(trial)
            comparisons.append(Comparison(fp.key, held, loss, chosen[fp.key], best_loss, error, held.label))
            check = start_checks[fp.key] = StartCheck(chosen[fp.key].label, best_loss, loss, error)
            if check.kept == "start":
                chosen, best, best_loss = trial, squared, loss
    judged = dict(chosen)  # the picks as the comparisons hold them: the check and the flips replace them
    detail_checks = {}
    if detail_support.DETAIL_CHECK:  # read here, so that a reanalysis can turn it off
        begin("detail check")
        chosen, detail_checks = detail_support.check_spreads(problem, judge, chosen, best, answers, sigma)
    begin("flips")
    chosen, _, _, flipped = try_flips(problem, judge, chosen, best, best_loss, dof(chosen))
    for fp in problem.fitted:
        other, pick = (other_versions or {}).get(fp.key), judged.get(fp.key)
        if other is None or pick is None:
            continue
        if pick is options[fp.key][0]:  # the map itself chosen: its other version is one too
            comparisons.append(release_comparison(fp.key, chosen[fp.key], pick, other))
        elif built_from_map(pick):
            # A model built from the map (a coarser level, regions, a constant): the same model built from the other
            # version is as good an answer as it, since the views did not tell the two maps apart.
            counterpart = same_model_of(pick, candidates_for(
                problem, fp, other.answer.reshape(np.shape(answers[fp.key])), sigma[fp.key], answers, value_sigma,
                whole_variance, None, None, (offered or {}).get(fp.key)))
            if counterpart is not None:
                comparisons.append(release_comparison(fp.key, chosen[fp.key], pick, other, counterpart.answer,
                                                      f"{pick.label} of the {other.version} map"))
    ambiguous = {}
    for fp in problem.fitted:
        widened = widen_for_ambiguity(chosen[fp.key], [c for c in comparisons if c.key == fp.key],
                                      (fp.mapping.hi - fp.mapping.lo) ** 2 / 12.0, judged[fp.key])
        if widened is not None:
            chosen[fp.key], ambiguous[fp.key] = widened
    chosen_terms = {key: with_ambiguity(c) for key, c in chosen.items() if c.terms is not None and c.sigma is not None}
    report = {}
    for fp in problem.fitted:
        pick = chosen[fp.key]
        entry = {"model": pick.model, "evidence": evidence[fp.name],
                 "evidence_standard_error": standard_errors[fp.name], "judged_on": judge.description}
        if pick.model in ("regions", "shared"):
            entry["regions"] = pick.detail.split(", ")[0]
        if pick.resolution is not None:  # the ladder level it holds (the grid it is written on is ``resolution``)
            entry["map_level"] = list(pick.resolution)
        if fp.key in refitted:
            entry["refitted"] = True
        if fp.key in traded:
            entry["traded_with"] = traded[fp.key]
            absorbed = "the " + " and ".join(traded[fp.key]) + " fitted beside it can take up its shading"
            entry["note"] = (f"{absorbed}, and the views do not prefer its relief to its start decisively: kept "
                             "at its start" if no_evidence.get(fp.key) else
                             f"{absorbed}, but the views prefer its relief to its start by more than two "
                             "standard errors and the margin: kept")
        elif no_evidence.get(fp.key):
            entry["note"] = "the views carry less information about it than its range does: kept at its start"
        elif fp.key in start_checks and start_checks[fp.key].kept == "start":
            entry["note"] = (f"the views do not prefer its chosen model ({start_checks[fp.key].choice}) to its start "
                             f"by more than {START_SIGMAS:g} standard errors: kept at its start")
        elif fp.key in overruled:
            entry["note"] = ("its curvature says the views barely constrain it, but they prefer the fitted value "
                             "to the start by more than two standard errors: kept")
        if fp.key in start_checks:
            entry["start_check"] = start_checks[fp.key].as_dict()
        if fp.key in detail_checks:
            entry["detail_check"] = detail_checks[fp.key].as_dict()
        if fp.name in flipped:
            entry["flips"] = flipped[fp.name].as_dict()
        if fp.key in ambiguous:
            entry["not_told_apart"] = ambiguous[fp.key]
        report[fp.name] = entry
    for fp in problem.fitted:
        filled = fill_unseen(fp, chosen[fp.key], options[fp.key])
        if filled is not None:
            chosen[fp.key], report[fp.name]["unseen_from"] = filled
    sigmas = {key: c.sigma for key, c in chosen.items() if c.sigma is not None}
    return current(chosen), report, sigmas, chosen_terms


@dataclass
class StartCheck:
    """A parameter's choice after the refit (``choice``, its label; ``loss``) judged against the start
    (``start_loss``), the standard error of their difference beside them: the choice is kept only where the views
    prefer it by more than ``START_SIGMAS`` of that error (do no harm: what the views do not decisively support
    does not move a value off its prior). Measured on the corpus's headline fits, analysed again: of the 41 choices
    that were not the start, all but three beat it by 5.6 standard errors or more; the metalness sphere's maps by
    2.7 (an error of 0.114 against the start's 0.408: kept), and ``fine_detail``'s 32² map of stripes finer than
    the pixels by 1.1, the one row that had ended above its start (docs/fitting.md, "The choice judged against the
    start")."""

    choice: str
    loss: float
    start_loss: float
    error: float

    @property
    def kept(self) -> str:
        return "choice" if self.start_loss - self.loss > START_SIGMAS * self.error else "start"

    def as_dict(self) -> dict:
        return {"choice": self.choice, "loss": self.loss, "start_loss": self.start_loss,
                "standard_error": self.error, "kept": self.kept}


def with_ambiguity(pick: Candidate) -> dict:
    """The pick's terms with "ambiguity": its variance beyond the sum of its own terms, what ``widen_for_ambiguity``
    and the flips (``fitting.flips``) added for the answers the views did not tell apart (the prior's cap can
    only take away)."""
    terms = {name: np.asarray(value, np.float64) for name, value in pick.terms.items()}
    total = sum(np.broadcast_to(value, np.shape(pick.sigma)) for value in terms.values())
    extra = np.maximum(np.asarray(pick.sigma, np.float64) ** 2 - total, 0.0)
    if np.any(extra > 1e-12):
        terms["ambiguity"] = extra
    return terms


@dataclass
class Comparison:
    """One judged difference: ``candidate`` (its ``loss``) against the parameter's choice then (``incumbent``, in a
    configuration whose loss was ``incumbent_loss``), with the standard error of their difference."""

    key: str
    candidate: Candidate
    loss: float
    incumbent: Candidate
    incumbent_loss: float
    error: float
    label: str


def release_comparison(key: str, pick: Candidate, judged: Candidate, other, counterpart=None,
                       label: str | None = None) -> Comparison:
    """The release's comparison of a map's two versions (``other``: ``fitting.release.OtherVersion``) as one of the
    selection's, the pick as ``judged`` its incumbent. ``counterpart``: the judged model built from the other
    version (``same_model_of``; None: the other version itself, where the map is the pick), under ``label`` (None:
    the version's). Its answer is moved by what the pick's answer moved since it was judged (a region the flips
    relabelled), so that its difference to ``pick`` is the two versions' own. The loss and standard error are the
    release's, the two maps': a model built from each of two maps the views do not tell apart is not told apart
    either (a mean of texels differs by less than they do)."""
    theirs = other.answer if counterpart is None else counterpart
    answer = np.asarray(pick.answer, np.float64) + (np.asarray(theirs, np.float64).reshape(judged.answer.shape)
                                                    - np.asarray(judged.answer, np.float64))
    candidate = replace(judged, answer=answer, sigma=None, terms=None, detail=other.version)
    return Comparison(key, candidate, other.loss, judged, other.kept_loss, other.error, label or other.label)


def built_from_map(pick: Candidate) -> bool:
    """Whether ``pick``'s answer is shaped by the map's texels, so that another answer of the map gives it a twin
    (``same_model_of``): not the start (``held``), a refitted model (its values are the views', the map only its
    starting point) or a value on its range's end."""
    return not (pick.model == "held" or pick.detail == AT_END or pick.detail.endswith("refitted"))


def same_model_of(pick: Candidate, others: list) -> Candidate | None:
    """The candidate among ``others`` (``candidates_for`` of another answer of the same map) that is ``pick``'s
    model, a model ``built_from_map``: the same label and grid; None where there is none."""
    return next((c for c in others if c.label == pick.label and np.shape(c.answer) == np.shape(pick.answer)), None)


def widen_for_ambiguity(pick: Candidate, comparisons: list, prior_variance: float = np.inf,
                        judged: Candidate | None = None):
    """(the pick with a wider sigma, [labels]) where the views did not tell another candidate apart from it, else
    None. ``judged``: the candidate as the comparisons judged it, where ``pick`` has changed since (its sigma
    narrowed by ``fitting.detail``, a region flipped by ``fitting.flips``); None: ``pick`` itself. Not told apart: a
    candidate judged against the pick whose loss was within ``TOLD_APART`` standard errors of the pick's, or one the
    pick displaced by less than that. Each texel's variance becomes at least its own
    plus the squared difference to each such candidate's answer: which of them is right the views do not say,
    so the answer may be as far off as they are from each other (Bayesian model averaging's between-model
    spread, here its largest term). Capped at the prior's variance (the range's spread), as every sigma is.
    Measured: WaterBottle under the sky at 120 s chose a roughness map over refitted base-colour regions by 0.17
    standard errors, the map 0.061 off the truth, the regions 0.041; the stripes of
    ``tests/fitting/test_uncertainty.py`` chose a map over a refitted constant by 0.19 standard errors, where the
    map is the better answer: the same evidence and opposite answers, so no rule of choice serves both, and the
    sigma must carry it."""
    if pick.sigma is None:
        return None
    judged = pick if judged is None else judged
    answer = np.asarray(pick.answer, np.float64)
    variance = np.asarray(pick.sigma, np.float64) ** 2
    widened, labels = variance.copy(), []
    for c in comparisons:
        if c.incumbent is judged and c.candidate is not judged:  # a challenger the pick kept out
            other, margin, label = c.candidate, c.loss - c.incumbent_loss, c.label
        elif c.candidate is judged and c.incumbent is not judged:  # the choice the pick displaced
            other, margin, label = c.incumbent, c.incumbent_loss - c.loss, c.incumbent.label
        else:
            continue
        if margin > TOLD_APART * c.error or np.shape(other.answer)[-1:] != answer.shape[-1:]:
            continue
        # On the pick's grid (a region model lives on its partition's, often finer than a map's last level).
        theirs = np.asarray(other.answer, np.float64)
        if theirs.shape != answer.shape:
            theirs = resize(theirs, answer.shape[:2]).reshape(answer.shape)
        difference = theirs - answer
        if not np.any(np.abs(difference) > 1e-9) or label in labels:
            continue
        widened = np.maximum(widened, variance + difference ** 2)
        labels.append(label)
    if not labels:
        return None
    return replace(pick, sigma=widened_sigma(widened, variance, prior_variance)), labels


def widened_sigma(widened, own_variance, prior_variance: float) -> np.ndarray:
    """The sigma of a variance ``widened`` beyond a candidate's ``own_variance``: capped at the prior's variance, as
    every sigma is, or at the own largest where that is wider already (a widening never narrows)."""
    return np.sqrt(np.minimum(widened, max(prior_variance, float(np.max(own_variance)))))


def fill_unseen(fp, pick: Candidate, options: list):
    """(candidate, source) for a map whose texels that no fitted view sees take the shared map's value (their
    region's), or None. No render changes (no fitted pixel sees them), so the judge cannot choose this; but
    the map goes on into other renderers (``fitted.glb``), where a region's value beats the start's."""
    shared = next((c for c in options if c.model == "shared"), None)
    if pick.model != "map" or shared is None or fp.coverage is None:
        return None
    unseen = np.asarray(fp.coverage) <= 0
    if unseen.shape != pick.answer.shape[:2] or not unseen.any():
        return None
    answer, sigma = pick.answer.copy(), np.asarray(pick.sigma, np.float64).copy()
    answer[unseen], sigma[unseen] = shared.answer[unseen], shared.sigma[unseen]
    return replace(pick, answer=answer, sigma=sigma), shared.detail


__all__ = ["select_models", "fitted_degrees_of_freedom", "widen_for_ambiguity", "at_range_end", "END_SIGMAS",
           "AT_END", "with_ambiguity", "Comparison", "release_comparison", "TOLD_APART",
           "information_weighted_constant", "HeldOutJudge", "NO_EVIDENCE", "relief_partners", "Candidate",
           "candidates_for", "ORDER", "StartCheck", "START_SIGMAS", "START_CHECK", "same_model_of", "built_from_map"]
