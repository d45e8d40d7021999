"""Do the views prefer the truth to the fit? A miss that the uncertainty calls confident, checked against the renders.

Where a fitted map lies many sigma from its truth, two things can be wrong: the fit stopped short of the data's
optimum (the truth renders better, and the sigma's ``distance`` term should have said so), or the data's optimum
itself is off the truth (the truth renders *worse*: the views, under the scene the fit models, prefer the wrong
value, and no local curvature can see it). This puts the truth back into the fit's answers, for every map with a
truth, in two ways: at the texels the uncertainty calls identifiable (sigma at most 5 % of the range) that lie more
than two sigma from the truth, and at every seen texel; and gives each one's loss against the fit's, judged as the
model selection judges (``fitting.select.HeldOutJudge``: every view at common random numbers, the held-out ones
included), in standard errors of the difference and in per cent.

    python benchmarks/truth_loss.py --fits DIR --case waterbottle_sky_joint --steps 1860 [--results OUT]

``--fits`` is the ``--out`` folder of ``benchmarks/corpus.py`` (or the ``out`` folder of a
``corpus_reanalyse.py`` run, whose sigmas are then the reanalysis's); the fit's checkpoint, maps and
uncertainty are read, nothing is written into it. The answers are the fit's estimates as its analysis starts
from them (each map decayed or released, as the views chose), on the map's own grid, which must be its metric
grid (a map fitted at the metric grid's resolution, as the corpus's are); the confident misses are looked for only
where the chosen model is the map itself (the sigma in ``uncertainty/`` is the chosen model's), and last every map
is put at its truth together. ``--grids 64,128,256``: then every map at its truth drawn on each of those grids (the
texture's box average within each of their texels), all together: where the map's grid is what keeps the truth
from rendering as well as the fit, a finer grid of the same truth closes the gap.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

#: A texel the uncertainty calls identifiable: sigma at most this share of the range (the report's threshold).
IDENTIFIABLE = 0.05


def trials(problem, answers: dict, folder: Path) -> dict:
    """{param: {"param" (its FittedParam), "key", "answer", "truth", "groups": {group: mask}}} for every map with a
    truth on its own grid (the answer and the truth on that grid, each group a boolean mask of the texels to put at
    the truth): ``seen``, and ``confident_misses`` where the chosen model is the map."""
    from fitting.resample import resize
    from scenes.images import read_image

    found = {}
    for fp in problem.fitted:
        answer = np.asarray(answers[fp.key], np.float64)
        sigma_file = folder / "uncertainty" / f"{fp.name}.exr"
        if fp.kind != "map" or fp.truth_metric is None or fp.metric_shape is None or not sigma_file.exists():
            continue
        if tuple(answer.shape[:2]) != tuple(fp.metric_shape):
            print(f"  {fp.name}: its map ({answer.shape[0]}x{answer.shape[1]}) is not on its metric grid: skipped")
            continue
        truth = np.asarray(fp.truth_metric, np.float64).reshape(answer.shape)
        sigma = read_image(str(sigma_file), "linear").astype(np.float64)[..., : answer.shape[-1]]
        # The chosen model's grid (a region model's is its partition's): its variance on the map's, as the report.
        sigma = np.sqrt(np.maximum(resize(sigma * sigma, answer.shape[:2]), 0.0)).reshape(answer.shape)
        span = fp.mapping.hi - fp.mapping.lo
        seen = np.broadcast_to((np.asarray(fp.metric_coverage) > 0)[..., None], answer.shape)
        groups = {"seen": seen}
        # The sigma is the chosen model's: it speaks of these texels only where the map itself was chosen.
        chosen = read_image(str(folder / "maps" / f"{fp.name}.exr"), "linear").astype(np.float64)
        chosen = resize(chosen[..., : answer.shape[-1]], answer.shape[:2]).reshape(answer.shape)
        if np.max(np.abs(chosen - answer)[seen], initial=0.0) < 1e-3:
            groups["confident_misses"] = seen & (sigma <= IDENTIFIABLE * span) & (np.abs(answer - truth) > 2 * sigma)
        found[fp.name] = {"param": fp, "key": fp.key, "answer": answer, "truth": truth, "groups": groups}
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fits", type=Path, required=True, help="the --out folder of a corpus run")
    parser.add_argument("--case", required=True, help="the corpus case's name (its folder under --fits)")
    parser.add_argument("--steps", type=int, required=True, help="the step count the fit ran with (its report's)")
    parser.add_argument("--results", type=Path, default=Path("truth_loss"))
    parser.add_argument("--grids", default="",
                        help="comma-separated grid sides: every map at its truth drawn on each, all together")
    parser.add_argument("--unbiased", action="store_true",
                        help="judge by the product of two independent renders' residuals (the squared error of the "
                             "render's expectation: a squared residual also holds the render's own variance, which "
                             "changes with the parameters; fitting.select.HeldOutJudge)")
    args = parser.parse_args(argv)
    try:
        grids = [int(side) for side in args.grids.split(",") if side.strip()]
    except ValueError:
        parser.error(f"--grids {args.grids}: expected comma-separated integers, e.g. 64,128,256")
    if any(side < 2 for side in grids):
        parser.error(f"--grids {args.grids}: every side must be at least 2")
    from corpus import case_table
    from fitting import config_from_dict, open_fit
    from fitting.corpus import case
    from fitting.select import HeldOutJudge, fitted_degrees_of_freedom

    folder = args.fits / args.case
    run = open_fit(config_from_dict(case_table(case(args.case), 120, args.steps, None)), folder)
    problem, answers = run.problem, run.released_estimates()
    judge = HeldOutJudge(problem, run.judge_spp, unbiased=args.unbiased)  # the model selection's samples
    dof = fitted_degrees_of_freedom(problem, answers)
    base = judge.residuals(answers)
    base_loss = judge.loss(base, dof)
    record = {"benchmark": "truth_loss", "command": " ".join(sys.argv), "case": args.case, "unbiased": args.unbiased,
              "machine": f"{os.cpu_count()}-core CPU ({platform.machine()}), {mi.variant()}",
              "fit_loss": base_loss, "params": {}}
    print(f"== {args.case}: the fit's loss {base_loss:.6g} (every view, common random numbers)")

    def judged(changed: dict, what: str) -> dict:
        """The renders with ``changed`` {key: answer} against the fit's, printed as ``what`` and returned."""
        squared = judge.residuals(dict(answers, **changed))
        loss = judge.loss(squared, dof)
        error = judge.standard_error(squared, base)
        word = "worse" if loss > base_loss else "better"
        print(f"  {what}: {abs(100 * (loss - base_loss) / base_loss):.2f} % {word} than the fit, "
              f"{abs(loss - base_loss) / max(error, 1e-300):.1f} standard errors")
        return {"loss": loss, "standard_error": error,
                "against_fit_se": (loss - base_loss) / error if error > 0 else None,
                "against_fit_percent": 100.0 * (loss - base_loss) / base_loss}

    found = trials(problem, answers, folder)
    for name, trial in found.items():
        entry = record["params"][name] = {}
        for group, mask in trial["groups"].items():
            if not mask.any():
                entry[group] = {"texels": 0}
                continue
            moved = trial["answer"].copy()
            moved[mask] = trial["truth"][mask]
            gap = trial["answer"][mask] - trial["truth"][mask]
            entry[group] = {"texels": int(mask.sum()), "rms_error": float(np.sqrt(np.mean(gap ** 2)))}
            entry[group].update(judged({trial["key"]: moved}, f"{name}, {group} at the truth ({int(mask.sum())} "
                                                               f"texels, {entry[group]['rms_error']:.3f} off in RMS)"))
    if len(found) > 1:  # each alone against the others' fitted answers, then all of them together
        together = {trial["key"]: np.where(trial["groups"]["seen"], trial["truth"], trial["answer"])
                    for trial in found.values()}
        record["every_map_at_the_truth"] = dict(
            {"maps": list(found)}, **judged(together, f"every map at the truth together ({', '.join(found)})"))
    if grids and found:  # the same truths drawn finer: does the grid keep them from rendering as the fit does?
        from fitting.resample import resize

        record["truth_on_grids"] = {}
        for side in grids:
            drawn = {}
            for trial in found.values():
                fp = trial["param"]
                truth = resize(np.asarray(fp.truth, np.float64), (side, side)).reshape(side, side, -1)
                drawn[trial["key"]] = np.clip(truth, fp.mapping.lo, fp.mapping.hi)
            errors = problem.map_errors(dict(answers, **drawn))
            record["truth_on_grids"][str(side)] = dict(
                {"rmse_seen": {name: errors.get(name) for name in found}},
                **judged(drawn, f"every map at its truth on {side}x{side} ({', '.join(found)}; "
                                + ", ".join(f"{errors.get(name, float('nan')):.4f}" for name in found)
                                + " off on the metric grid)"))
    args.results.mkdir(parents=True, exist_ok=True)
    out = args.results / f"truth_loss_{args.case}{'_unbiased' if args.unbiased else ''}.json"
    out.write_text(json.dumps(record, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
