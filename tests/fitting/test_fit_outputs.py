"""What a person sees of a fit: one page that links only what exists, a bar that counts the budget that binds."""
import json
import re

import pytest

import materials  # noqa: F401

from fit_fixtures import map_config
from fitting import fit


def _links(page: str) -> set[str]:
    return set(re.findall(r"(?:href|src)='([^']+)'", page))


def _check_page(out):
    page = (out / "index.html").read_text()
    links = _links(page)
    assert links, "the page links the maps, curves and renders"
    for link in links:
        assert (out / link).is_file(), f"index.html links {link}, which does not exist"
    return page, links


def test_the_page_exists_while_interrupted_and_after_resume_with_the_final_figures(tmp_path):
    out = tmp_path / "out"
    fit(map_config(), out, stop_after=3)
    page, links = _check_page(out)
    assert "maps/roughness.png" in links and "loss.png" in links
    assert "interrupted: continue with --resume" in page
    fit(map_config(), out, resume=True)
    page, links = _check_page(out)
    report = json.loads((out / "report.json").read_text())
    assert report["final"] and "(final)" in page
    rmse = report["params"]["roughness"]["rmse_seen"]
    assert f"{rmse:.4f}" in page, "the page shows the report's final map error"
    assert {"renders/view_00.png", "truth/roughness.png", "error/roughness.png"} <= links
    # The release is on by default: the page says which branch the views kept.
    assert re.search(r"roughness: release</th><td>(decayed|released) kept \(the released map rendered", page)
    # And where the analysis's time went, its costliest stage first.
    costliest = max(report["analysis_stages"], key=report["analysis_stages"].get)
    assert re.search(rf"seconds \(analysis\)</th><td>[0-9.]+: {costliest} [0-9.]+, ", page), page
    # What keeps the texels that are not identifiable so, largest first (this short fit leaves most of them so).
    causes = report["params"]["roughness"]["unidentifiable_by"]
    assert causes, report["params"]["roughness"]
    largest = max(causes, key=causes.get).replace("_", " ")
    assert re.search(rf"roughness: not identifiable, by</th><td>{largest} \d+ % of seen texels", page)


def test_the_release_line_says_which_branch_was_kept_and_by_how_much():
    from fitting.outputs import release_text

    entry = {"kept": "released", "loss_released": 0.0116, "loss_decayed": 0.0146, "standard_error": 0.0012,
             "at_step": 3629}
    assert release_text(entry) == ("released kept (the released map rendered 20.5% better, 2.5 standard errors; "
                                   "released at step 3629)")
    assert release_text({"kept": "decayed", "loss_released": 0.101, "loss_decayed": 0.1,
                         "standard_error": 0.0}) == "decayed kept (the released map rendered 1.0% worse)"
    assert release_text({"kept": "decayed"}) == "decayed kept"


@pytest.mark.parametrize("seconds,iterations,step_seconds,expected", [
    (120, 100_000, 0.07, True),   # ~1700 steps fit in 120 s: the clock ends the fit
    (120, 100, 0.07, False),      # 100 steps take 7 s: the step budget ends it
    (None, 100, 0.07, False),     # no time budget at all
    (10, 500, None, True),        # no pace known yet: a time budget is taken to bind
])
def test_the_bar_counts_the_budget_that_binds(seconds, iterations, step_seconds, expected):
    from fitting.progress import Progress

    assert Progress.binds_on_time(seconds, iterations, 0, step_seconds) is expected


def test_a_fits_bar_total_is_seconds_or_steps():
    from types import SimpleNamespace

    from fitting.progress import Progress
    from fitting.state import FitState

    def bar_for(seconds, iterations):
        run = SimpleNamespace(settings=map_config(iterations=iterations, seconds=seconds, progress=True).fit,
                              state=FitState(), problem=SimpleNamespace(fitted=[]), latents=None, step_seconds=0.05)
        bar = Progress(run)
        bar.close()
        return bar.time_bound, bar.total

    assert bar_for(30.0, 100_000) == (True, 30.0), "a time-budgeted fit's bar counts its seconds"
    assert bar_for(None, 40) == (False, 40), "an iteration-budgeted fit's bar counts its steps"
