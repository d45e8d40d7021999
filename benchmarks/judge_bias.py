"""The model selection's judge against its unbiased form: loss differences between answers of one finished fit.

A judge's squared residual holds the render's own variance as well as its error, and that variance changes with the
parameters, so even at common random numbers a difference between two answers counts it; it falls as 1 / spp. The
unbiased judge (``fitting.select.HeldOutJudge(unbiased=True)``) takes the product of two independent renders'
residuals instead. This prints, for each answer, its loss minus the first answer's and the standard error, with the
squared residual at each ``--spp`` and with the product at the first, and writes a JSON record.

    python benchmarks/judge_bias.py --case duck --fits FITS --steps 30 \\
        --answer roughness=0.9638,metallic=0.0013 --answer roughness=0.988,metallic=0 \\
        --answer roughness=1,metallic=0 --spp 32,128 --results DIR

``FITS`` is the ``--out`` folder of ``benchmarks/corpus.py`` (its case folder holds the fit); each ``--answer`` sets
fitted constants by name, the others keep the fit's answers.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import materials  # noqa: E402,F401  (first: libLLVM and the variant)

import numpy as np  # noqa: E402

from records import machine, write_record  # noqa: E402


def parse_answer(text: str) -> dict:
    """``roughness=0.988,metallic=0`` -> {"roughness": 0.988, "metallic": 0.0}."""
    found = {}
    for part in text.split(","):
        name, _, value = part.partition("=")
        try:
            found[name.strip()] = float(value)
        except ValueError:
            raise SystemExit(f"pbrfit: error: --answer {text}: {part!r} is not NAME=NUMBER") from None
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", required=True)
    parser.add_argument("--fits", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=None, help="the step count the fit ran with, if any")
    parser.add_argument("--seconds", type=float, default=120)
    parser.add_argument("--answer", action="append", required=True, metavar="NAME=VALUE,...")
    parser.add_argument("--spp", default="32,128")
    parser.add_argument("--results", type=Path, default=Path("."))
    args = parser.parse_args(argv)
    from corpus import case_table
    from fitting import config_from_dict, open_fit
    from fitting.corpus import case
    from fitting.select import HeldOutJudge

    run = open_fit(config_from_dict(case_table(case(args.case), args.seconds, args.steps, None)),
                   args.fits / args.case)
    fitted = run.released_estimates()
    by_name = {fp.name: fp for fp in run.problem.fitted}
    answers = []
    for text in args.answer:
        answer = dict(fitted)
        for name, value in parse_answer(text).items():
            if name not in by_name or by_name[name].kind != "constant":
                raise SystemExit(f"pbrfit: error: --answer {text}: {name!r} is not a fitted constant of "
                                 f"{args.case} ({', '.join(n for n, fp in by_name.items() if fp.kind == 'constant')})")
            answer[by_name[name].key] = np.full(np.shape(fitted[by_name[name].key]), value)
        answers.append((text, answer))
    spps = [int(s) for s in args.spp.split(",")]
    rows = []
    for unbiased, counts in ((False, spps), (True, spps[:1])):
        for spp in counts:
            judge = HeldOutJudge(run.problem, spp, unbiased=unbiased)
            found = [judge.residuals(answer) for _, answer in answers]
            first = judge.loss(found[0], 0)
            for (text, _), residuals in zip(answers[1:], found[1:]):
                row = {"answer": text, "against": answers[0][0], "unbiased": unbiased, "spp": spp,
                       "difference": judge.loss(residuals, 0) - first,
                       "standard_error": judge.standard_error(residuals, found[0])}
                rows.append(row)
                kind = "product of two renders" if unbiased else "squared residual"
                print(f"{kind:22s} {spp:4d} spp  {text}  minus  {answers[0][0]}:  {row['difference']:+.3e}"
                      f"  (standard error {row['standard_error']:.1e})", flush=True)
    write_record(args.results, "judge_bias.json", {"benchmark": "judge_bias", "command": " ".join(sys.argv),
                                                   "machine": machine(), "case": args.case, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
