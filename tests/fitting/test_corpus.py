"""The corpus in the package (fitting/corpus.py): what a study reads by a case's name.

The cases themselves (their truths, scenes and views) are tested in tests/scenes/test_corpus_cases.py.
"""
try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib
from pathlib import Path

import pytest

import materials  # noqa: F401  (first: libLLVM and the variant)
from fitting import config_from_dict, corpus

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name, example", [("metalness", "metalness.toml"), ("bump", "bump_height.toml")])
def test_the_real_cases_keep_their_examples_views(name, example):
    # The package has no examples/ folder once installed, so the cases hold a copy of their [target].
    on_disk = tomllib.loads((ROOT / "examples" / example).read_text())["target"]
    assert corpus.EXAMPLE_TARGETS[example] == on_disk


def test_study_config_is_toml_shaped_and_the_scene_function_comes_back_by_name():
    data, needs_scene = corpus.study_config("piecewise")
    assert needs_scene and "scene_dict" not in data["scene"]
    assert data["fit"] == {"params": ["roughness", "metallic"], "seconds": corpus.SECONDS,
                           "iterations": corpus.ITERATIONS}
    data["fit"]["seconds"] = 1.0  # a copy: the cached case is untouched
    assert corpus.study_config("piecewise")[0]["fit"]["seconds"] == corpus.SECONDS
    function = corpus.scene_function("piecewise")
    assert callable(function) and function is corpus.scene_function("piecewise")
    scene = function()
    assert scene["ball"]["bsdf"]["type"] == "gltf_pbr" and scene is not function(), "a fresh dict per scene"
    config = config_from_dict({**data, "scene": {**data["scene"], "scene_dict": function}})
    assert config.fit.params == ["roughness", "metallic"]


def test_an_unknown_case_is_named_with_the_nearest():
    with pytest.raises(corpus.CaseUnavailable, match=r"no corpus case 'piecewse' \(did you mean 'piecewise'\?\)"):
        corpus.case("piecewse")


def test_the_benchmarks_module_reexports_the_package():
    from benchmarks import corpus_cases

    assert corpus_cases.cases is corpus.cases and corpus_cases.case_dark is corpus.case_dark
    assert set(corpus_cases.cases()) == set(corpus.cases()) and len(corpus.cases()) == 22


def _run_record(path, seconds, cases):
    import json

    record = {"benchmark": "corpus", "command": f"python benchmarks/corpus.py --cases {','.join(cases)}",
              "machine": "2-core CPU", "mitsuba": "3.9.1", "seconds_per_case": seconds, "full_budget": 120.0,
              "skipped": [], "cases": {name: {"title": name, "value": value, "params": {"roughness": {
                  "rmse_initial": 0.2, "rmse_seen": 0.1, "baseline_rmse": 0.3, "calibration": 0.5, "model": "map",
                  "above_start": False}}}
                  for name, value in cases.items()}}
    path.write_text(json.dumps(record))
    return path


def test_runs_made_in_parts_merge_in_the_corpus_order_the_last_run_winning(tmp_path):
    import json

    from benchmarks import corpus as runner

    first = _run_record(tmp_path / "a.json", 120.0, {"waterbottle_sky": 1, "atlas": 1})
    second = _run_record(tmp_path / "b.json", 120.0, {"dark": 2, "atlas": 2})
    merged = runner.merge([first, second])
    assert list(merged["cases"]) == ["atlas", "dark", "waterbottle_sky"]
    assert merged["cases"]["atlas"]["value"] == 2 and merged["cases"]["waterbottle_sky"]["value"] == 1
    assert merged["cases"]["dark"]["command"].endswith("--cases dark,atlas")
    assert [m["cases"] for m in merged["merged_from"]] == [["waterbottle_sky", "atlas"], ["dark", "atlas"]]
    # A merged record merges again, each case with the command that measured it.
    (tmp_path / "ab.json").write_text(json.dumps(merged))
    again = runner.merge([tmp_path / "ab.json"])
    assert again["cases"]["dark"]["command"].endswith("--cases dark,atlas")
    assert again["cases"]["waterbottle_sky"]["command"].endswith("--cases waterbottle_sky,atlas")
    other = _run_record(tmp_path / "c.json", 40.0, {"dark": 3})
    with pytest.raises(runner.UsageError, match=r"different budgets per case .*c\.json: 40 s"):
        runner.merge([first, other])
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(runner.UsageError, match=r"broken\.json: not a corpus record"):
        runner.merge([first, tmp_path / "broken.json"])
    # A variant of the method merges with runs of the same variant only, and the merge says which it was.
    variant = tmp_path / "d.json"
    variant.write_text(json.dumps(dict(json.loads(second.read_text()), method_options={"detail_release": 0.25})))
    with pytest.raises(runner.UsageError, match=r"different method options .*detail_release = the default / 0\.25"):
        runner.merge([first, variant])
    assert "method_options" not in merged
    assert runner.merge([variant, variant])["method_options"] == {"detail_release": 0.25}


def test_a_reanalysis_of_the_same_fits_replaces_their_figures_in_a_merge(tmp_path):
    import json

    from benchmarks import corpus as runner

    run = _run_record(tmp_path / "a.json", 120.0, {"dark": 1, "atlas": 1})
    again = tmp_path / "re.json"
    figures = {"rmse_seen": 0.25, "calibration": 0.97, "model": "regions", "regions": "base colour (4)"}
    again.write_text(json.dumps({"benchmark": "corpus_reanalyse", "command": "reanalyse",
                                 "cases": {"dark": {"after": {"roughness": figures}}}}))
    later = _run_record(tmp_path / "b.json", 120.0, {"atlas": 2})
    merged = runner.merge([run, again, later])
    dark, atlas = merged["cases"]["dark"]["params"]["roughness"], merged["cases"]["atlas"]["params"]["roughness"]
    assert (dark["calibration"], dark["model"], dark["rmse_seen"]) == (0.97, "regions", 0.25)
    assert dark["above_start"] and abs(dark["ratio"] - 1.2) < 1e-12 and merged["cases"]["dark"]["analysis"] == "reanalyse"
    assert (atlas["calibration"], atlas["model"]) == (0.5, "map") and not atlas["above_start"]
    assert merged["cases"]["atlas"]["value"] == 2 and "analysis" not in merged["cases"]["atlas"]
    with pytest.raises(runner.UsageError, match=r"case 'dark' is in none of the runs merged before it"):
        runner.merge([again, run])


def test_a_variant_run_without_the_tutorial_loop_takes_its_figures_from_the_defaults_run(tmp_path):
    import json

    from benchmarks import corpus as runner

    loop = _run_record(tmp_path / "loop.json", 120.0, {"dark": 1, "atlas": 1})
    variant = json.loads(_run_record(tmp_path / "v.json", 120.0, {"dark": 2}).read_text())
    variant["method_options"] = {"detail_release": 0.25}
    for record in variant["cases"].values():
        record["baseline"] = {"steps": None, "seconds": None}
        record["params"]["roughness"].update(rmse_seen=0.05, baseline_rmse=None)
    (tmp_path / "v.json").write_text(json.dumps(variant))
    loop_data = json.loads(loop.read_text())
    for record in loop_data["cases"].values():
        record["baseline"] = {"steps": 900, "seconds": 120.0}
    loop.write_text(json.dumps(loop_data))
    merged = runner.with_tutorial_from(runner.merge([tmp_path / "v.json"]), loop)
    dark = merged["cases"]["dark"]
    assert dark["baseline"]["steps"] == 900 and dark["baseline"]["source"].endswith("loop.json")
    assert dark["params"]["roughness"]["baseline_rmse"] == 0.3 and abs(dark["params"]["roughness"]["ratio"] - 6) < 1e-12
    assert merged["tutorial_from"]["file"].endswith("loop.json")
    runner.write_chart(tmp_path, merged)
    assert (tmp_path / "corpus.png").stat().st_size > 0
    assert runner.chart_note(merged).endswith("the tutorial loop at 120 s from loop.json")
    # A row that ran the loop itself, or took it from another record, is said so in the chart's subtitle.
    own = dict(merged, cases=dict(merged["cases"], atlas=dict(dark, baseline={"steps": 800, "seconds": 120.0}),
                                  duck=dict(dark, baseline={"steps": 700, "seconds": 120.0, "source": "x/duck.json"})))
    assert runner.chart_note(own).endswith("from loop.json, duck.json, the cases' own runs"), runner.chart_note(own)
    # A case the loop's run lacks, or another budget, is named; nothing is made up.
    missing = json.loads((tmp_path / "v.json").read_text())
    missing["cases"]["waterbottle_sky"] = missing["cases"]["dark"]
    (tmp_path / "m.json").write_text(json.dumps(missing))
    with pytest.raises(runner.UsageError, match=r"loop\.json: case 'waterbottle_sky' has no tutorial loop's figures"):
        runner.with_tutorial_from(runner.merge([tmp_path / "m.json"]), loop)
    other = _run_record(tmp_path / "forty.json", 40.0, {"dark": 1})
    with pytest.raises(runner.UsageError, match=r"forty\.json: its budget is 40 s per case"):
        runner.with_tutorial_from(runner.merge([tmp_path / "v.json"]), other)
    with pytest.raises(runner.UsageError, match=r"only with --merge"):
        runner.parse(["--tutorial-from", str(loop)])


def test_a_reanalysis_takes_the_variant_its_fits_ran_with_and_names_a_bad_one(tmp_path):
    from benchmarks import corpus_reanalyse

    with pytest.raises(SystemExit, match=r"--fit 'detal=1': the fit table has no option 'detal'"):
        corpus_reanalyse.main(["--fits", str(tmp_path), "--cases", "dark", "--fit", "detal=1",
                               "--results", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists(), "nothing written for a refused command"


def test_the_step_check_names_a_folder_without_a_fit_and_writes_nothing(tmp_path):
    from benchmarks import step_check

    (tmp_path / "dark").mkdir()
    with pytest.raises(SystemExit, match=r"dark: no fit checkpoint here"):
        step_check.main(["--fits", str(tmp_path), "--case", "dark", "--steps", "10", "--results", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_the_rows_are_counted_against_the_issues_targets():
    from benchmarks import corpus as runner

    def row(seen, ratio, identifiable, calibration, fraction, above=False):
        return {"rmse_seen": seen, "ratio": ratio, "rmse_identifiable": identifiable, "calibration": calibration,
                "identifiable_fraction": fraction, "above_start": above}

    records = {"a": {"params": {"x": row(0.01, 12.0, 0.01, 0.95, 0.8), "y": row(0.2, 0.5, None, 0.5, 0.0, True)}},
               "b": {"params": {"x": row(0.04, 2.0, 0.06, 0.9, 0.7)}}, "c": {"error": "failed"},
               "d": {"params": {"x": row(0.04, None, 0.05, None, None)}}}
    t = runner.tally(records)
    assert t["ahead"] == {"met": 2, "of": 3} and t["ratio"] == {"met": 1, "of": 3}
    assert t["above_start"] == {"met": 1, "of": 4} and t["rmse_identifiable"] == {"met": 2, "of": 3}
    assert t["calibration"] == {"met": 2, "of": 3} and t["identifiable_fraction"] == {"met": 2, "of": 3}


def test_a_variant_at_what_is_now_the_default_is_titled_as_the_defaults():
    import dataclasses

    from benchmarks import corpus as runner
    from fitting.config import FitSettings

    defaults = {f.name: f.default for f in dataclasses.fields(FitSettings)}
    assert runner.beyond_defaults({"detail_release": defaults["detail_release"]}) == {}
    assert runner.beyond_defaults({"detail_release": defaults["detail_release"] + 0.5}) == {
        "detail_release": defaults["detail_release"] + 0.5}
    assert runner.beyond_defaults(None) == {}


def test_a_method_variant_is_set_for_every_case_alike_and_a_bad_one_named():
    from benchmarks import corpus as bench

    args = bench.parse(["--fit", "detail_release=0.25", "--fit", "fit.detail_decay=0.1", "--no-tutorial"])
    assert args.method == {"detail_release": 0.25, "detail_decay": 0.1} and args.no_tutorial
    assert bench.parse([]).method == {} and not bench.parse([]).no_tutorial
    for name in ("metalness", "smooth"):
        case = corpus.cases()[name]()
        if case is None:
            continue
        table = bench.case_table(case, 120.0, method=args.method)
        assert table["fit"]["detail_release"] == 0.25 and table["fit"]["params"] == case["config"]["fit"]["params"]
        assert "detail_release" not in case["config"]["fit"]  # the case itself is left as it is
        config_from_dict(table)  # a config the fitter takes
    for bad, says in (("detal=1", "no option 'detal'"), ("detail_release", "NAME=VALUE"),
                      ("params=['x']", "the case's or the budget's"), ("init={roughness = 0.5}", "the case's"),
                      ("detail_release=[1", "not a TOML value")):
        with pytest.raises(bench.UsageError, match=says):
            bench.parse(["--fit", bad])


def test_a_run_records_the_settings_it_fitted_with_and_a_merge_compares_them(tmp_path):
    import json

    from benchmarks import corpus as runner
    from fitting.config import FitSettings

    settings = runner.method_settings({"islands": False})
    assert settings["islands"] is False and settings["detail_release"] == FitSettings().detail_release
    assert not set(runner.NOT_METHOD) & set(settings), "the budget and the case's params are not the method's"
    json.dumps(settings)  # it goes into the record as it is

    def run(name, method, commit):
        path = _run_record(tmp_path / name, 120.0, {"dark": 1})
        path.write_text(json.dumps(dict(json.loads(path.read_text()), method=method, commit=commit)))
        return path

    a = run("a.json", runner.method_settings(None), "abc")
    b = run("b.json", runner.method_settings(None), "def")
    merged = runner.merge([a, b])
    assert merged["method"] == runner.method_settings(None) and merged["commit"] == ["abc", "def"]
    # A merged record merges again (its commits are a list), e.g. to take the tutorial loop's figures from another.
    again = tmp_path / "merged.json"
    again.write_text(json.dumps(merged))
    assert runner.merge([again, run("d.json", runner.method_settings(None), "abc")])["commit"] == ["abc", "def"]
    # Neither run named an option, but a default differs between them: a different method.
    changed = run("c.json", dict(runner.method_settings(None), islands=not FitSettings().islands), "ghi")
    with pytest.raises(runner.UsageError, match=r"different settings \(.*a\.json against .*c\.json: islands = "):
        runner.merge([a, changed])
    # A record from before the settings were recorded cannot be shown to match one that records them.
    old = _run_record(tmp_path / "old.json", 120.0, {"atlas": 1})
    with pytest.raises(runner.UsageError, match=r"a\.json records the settings .*/old\.json does not"):
        runner.merge([a, old])
    assert "method" not in runner.merge([old, old])


def test_a_merge_lets_runs_differ_in_islands_only_where_the_cases_have_one_uv_island(tmp_path):
    import json

    from benchmarks import corpus as runner

    def run(name, cases, options):
        path = _run_record(tmp_path / name, 120.0, cases)
        path.write_text(json.dumps(dict(json.loads(path.read_text()), method_options=options)))
        return path

    # ``dark`` (a sphere primitive: one island) from a run of another variant; ``atlas`` (54 islands) from one.
    old = run("old.json", {"dark": 1, "piecewise": 1}, {"islands": False})
    new = run("new.json", {"atlas": 2}, {})
    with pytest.raises(runner.UsageError, match=r"different method options"):
        runner.merge([old, new])
    merged = runner.merge([old, new], ("islands",))
    assert list(merged["cases"]) == ["atlas", "dark", "piecewise"] and "method_options" not in merged
    assert merged["unaffected"]["islands"]["cases"] == ["dark", "piecewise"]
    runner.write_chart(tmp_path, merged)
    # The runs still may not differ in anything else.
    other = run("other.json", {"dark": 4}, {"islands": False, "detail_decay": 0.5})
    with pytest.raises(runner.UsageError, match=r"beyond islands .*detail_decay"):
        runner.merge([other, new], ("islands",))
    with pytest.raises(runner.UsageError, match=r"--unaffected seed: not an option a merge can check"):
        runner.merge([old, new], ("seed",))


def test_a_merge_refuses_cases_with_several_islands_from_two_variants(tmp_path):
    import json

    from benchmarks import corpus as runner

    if runner.corpus_cases.cases()["waterbottle_sky"]() is None:
        pytest.skip("the shared WaterBottle asset is absent")
    one = _run_record(tmp_path / "one.json", 120.0, {"atlas": 1, "dark": 1})
    one.write_text(json.dumps(dict(json.loads(one.read_text()), method_options={"islands": False})))
    two = _run_record(tmp_path / "two.json", 120.0, {"waterbottle_sky": 1})
    with pytest.raises(runner.UsageError, match=r"the cases atlas, waterbottle_sky would change with islands"):
        runner.merge([one, two], ("islands",))


def test_a_reanalysis_prints_its_figures_as_numbers_not_cut_strings():
    from benchmarks.corpus_reanalyse import shown

    assert shown(1.4901161193847656e-08) == "1.49e-08", "an error at the start's own value, not 1.4901"
    assert shown(0.15084442499409192) == "0.1508" and shown([32, 32]) == "32x32"
    assert shown(None) == "None" and shown("regions") == "regions"


@pytest.mark.parametrize("grids, message", [("64,x", "expected comma-separated integers"),
                                            ("1,64", "every side must be at least 2")])
def test_the_truth_loss_grids_are_checked_before_any_fit_is_opened(tmp_path, capsys, grids, message):
    from benchmarks import truth_loss

    with pytest.raises(SystemExit):
        truth_loss.main(["--fits", str(tmp_path), "--case", "dark", "--steps", "10", "--grids", grids,
                         "--results", str(tmp_path / "out")])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_texel_whose_truth_holds_a_border_is_told_from_a_flat_one():
    from types import SimpleNamespace

    import numpy as np

    from benchmarks.corpus_analysis import truth_span

    truth = np.full((8, 8, 1), 0.2)
    truth[:, 3:] = 0.9  # a border inside the first column of 2 x 2 metric texels (texture columns 0-3)
    span = truth_span(SimpleNamespace(truth=truth, metric_shape=(2, 2)))
    assert span.shape == (2, 2) and np.allclose(span[:, 0], 0.7) and np.allclose(span[:, 1], 0.0)


def test_a_ratio_over_an_error_of_nought_is_printed_as_a_bound():
    from benchmarks import corpus as runner

    assert runner.ratio_text(0.101 / 1.49e-08) == ">1000x" and runner.ratio_text(2.94) == "2.9x"
    assert runner.ratio_text(None) == runner._fmt(None)


def test_the_loop_at_the_whole_time_reads_its_error_at_the_budget_from_the_same_run():
    from benchmarks import tutorial_total_time as total

    history = [{"step": 0, "t": 0.0, "map_error": {"r": 0.5}}, {"step": 1, "t": 60.0, "map_error": {"r": 0.3}},
               {"step": 2, "t": 120.5, "map_error": {"r": 0.2}}, {"step": 3, "t": 150.0, "map_error": {"r": 0.1}}]
    assert total.error_at(history, 120.0) == {"r": 0.3}, "the last step inside the budget, not the one past it"
    assert total.error_at(history, 0.0) == {"r": 0.5} and total.error_at(history, 1e9) == {"r": 0.1}
    records = {"a": {"params": {"r": {"pbrfit_rmse_seen": 0.01, "tutorial_at_budget": 0.05, "tutorial_at_total": 0.02,
                                      "ratio_at_budget": 5.0, "ratio_at_total": 2.0},
                                "m": {"pbrfit_rmse_seen": 0.0, "tutorial_at_budget": 0.0, "tutorial_at_total": 0.0,
                                      "ratio_at_budget": None, "ratio_at_total": None}}}}
    assert total.tally(records) == {"budget": {"rows": 1, "ahead": 1, "three_times": 1},
                                    "total": {"rows": 1, "ahead": 1, "three_times": 0}}


def test_the_loop_at_the_whole_time_names_a_bad_record_and_runs_nothing(tmp_path, capsys):
    import json

    from benchmarks import tutorial_total_time as total

    (tmp_path / "broken.json").write_text("{not json")
    (tmp_path / "reanalysis.json").write_text(json.dumps({"cases": {"dark": {"analysis_seconds": 12.0}}}))
    (tmp_path / "corpus.json").write_text(json.dumps({"cases": {"dark": {"params": {}}}}))
    assert total.main(["--corpus", str(tmp_path / "broken.json"), "--analysis", str(tmp_path / "reanalysis.json"),
                       "--results", str(tmp_path / "out")]) == 2
    assert "broken.json: not JSON" in capsys.readouterr().err
    assert total.main(["--corpus", str(tmp_path / "corpus.json"), "--analysis", str(tmp_path / "reanalysis.json"),
                       "--cases", "dark,atlas", "--results", str(tmp_path / "out")]) == 2
    assert "--cases: atlas: not in both" in capsys.readouterr().err
    assert not (tmp_path / "out").exists(), "nothing written for a refused command"


def test_a_constant_set_for_a_run_is_in_its_settings_and_a_merge_never_mixes_it(tmp_path, monkeypatch):
    """``--set MODULE.NAME=VALUE`` (``records.override``): the constant changed for the run, its old and new values
    recorded, and the new one among the run's settings, so that a merge refuses a run without it; a name that is no
    constant of the method is named in one line."""
    import json

    from benchmarks import corpus as runner
    from benchmarks.records import override
    from fitting import problem

    monkeypatch.setattr(problem, "LEVELS_BEYOND_VIEWS", problem.LEVELS_BEYOND_VIEWS)  # restored after the test
    assert runner.parse(["--set", "fitting.problem.LEVELS_BEYOND_VIEWS=1"]).set == [
        "fitting.problem.LEVELS_BEYOND_VIEWS=1"]
    changed = dict([override("fitting.problem.LEVELS_BEYOND_VIEWS=1")])
    assert problem.LEVELS_BEYOND_VIEWS == 1
    assert changed == {"fitting.problem.LEVELS_BEYOND_VIEWS": {"was": "0", "now": "1"}}
    settings = runner.method_settings(None, changed)
    assert settings["fitting.problem.LEVELS_BEYOND_VIEWS"] == "1"

    def run(name, method):
        path = _run_record(tmp_path / name, 120.0, {"dark": 1})
        path.write_text(json.dumps(dict(json.loads(path.read_text()), method=method, commit="abc")))
        return path

    with pytest.raises(runner.UsageError, match="different settings .*LEVELS_BEYOND_VIEWS = '1' / the default"):
        runner.merge([run("set.json", settings), run("plain.json", runner.method_settings(None))])
    with pytest.raises(SystemExit, match="--set fitting.problem.LEVELS_BEYOND=1: AttributeError"):
        override("fitting.problem.LEVELS_BEYOND=1")
