"""gf.evaluation.selection and ``gf select``: the validation best per group, its test value, mean +- s.e. over the
training seeds, keyed on every spec field (time_grid included), ties, and missing cells named. Every expected number
is worked out by hand in the comments."""

from __future__ import annotations

import json
import math

import pytest

from gf.evaluation.selection import (MissingCell, cells, mean_se, nearest, report, select, select_main,
                                     setting_fields, setting_of)

M = "score"


def row(solver="euler", k=10, w=1.0, temp=None, value=0.0, seed=1, **extra):
    """A result row as gf evaluate writes it: the spec's fields (a solver's unread options are None) and a metric."""
    r = {"solver": solver, "steps": k, "guidance": w, "seed": seed, "precision": "32", "noise_std": 1.0,
         "temperature": temp, M: value}
    r.update(extra)
    return r


# --- the rule -------------------------------------------------------------------------------------------------

VAL = {0: [row(w=1.0, value=0.30), row(w=2.0, value=0.28), row(w=3.0, value=0.10)],
       1: [row(w=1.0, value=0.35), row(w=2.0, value=0.42), row(w=3.0, value=0.12)]}


@pytest.mark.parametrize("maximize, w, mean, se", [
    # w = 1: (0.30 + 0.35) / 2 = 0.325; w = 2: (0.28 + 0.42) / 2 = 0.35; w = 3: (0.10 + 0.12) / 2 = 0.11
    (True, 2.0, 0.35, 0.07),    # s.e. of (0.28, 0.42): sqrt((0.07^2 + 0.07^2) / 1 / 2) = 0.07
    (False, 3.0, 0.11, 0.01),   # s.e. of (0.10, 0.12): 0.01
])
def test_select_takes_the_best_mean_over_the_runs(maximize, w, mean, se):
    (c,) = select(VAL, M, maximize=maximize)
    assert c.setting["guidance"] == w
    assert c.validation_mean == pytest.approx(mean) and c.validation_se == pytest.approx(se)
    assert c.runs == (0, 1) and c.candidates == 3


def test_the_mean_over_runs_can_pick_what_no_single_run_picks():
    # run 0's best is w = 1 (0.50), run 1's is w = 3 (0.60); the means: w=1 0.30, w=2 0.40, w=3 0.35
    runs = {0: [row(w=1.0, value=0.50), row(w=2.0, value=0.45), row(w=3.0, value=0.10)],
            1: [row(w=1.0, value=0.10), row(w=2.0, value=0.35), row(w=3.0, value=0.60)]}
    (c,) = select(runs, M)
    assert c.setting["guidance"] == 2.0 and c.validation_mean == pytest.approx(0.40)
    assert c.validation_per_run == {0: 0.45, 1: 0.35}


@pytest.mark.parametrize("values, se", [
    ([0.4, 0.6], 0.1),                     # deviations +-0.1: sqrt(0.02 / 1 / 2) = 0.1
    ([0.2, 0.4, 0.9], math.sqrt(0.26 / 6)),  # mean 0.5, deviations -0.3, -0.1, 0.4: sqrt(0.26 / 2 / 3)
    ([1.0, 1.0, 1.0, 1.0], 0.0),
])
def test_mean_se_by_hand(values, se):
    m, s = mean_se(values)
    assert m == pytest.approx(sum(values) / len(values)) and s == pytest.approx(se)


def test_mean_se_of_one_value_has_no_standard_error():
    m, s = mean_se([0.3])
    assert m == 0.3 and math.isnan(s)


def test_report_gives_the_chosen_setting_s_test_mean_and_se_over_the_runs():
    (c,) = select(VAL, M)  # w = 2
    test = {0: [row(w=2.0, value=0.2, seed=0), row(w=1.0, value=0.9, seed=0)],
            1: [row(w=2.0, value=0.4, seed=0), row(w=1.0, value=0.9, seed=0)]}
    rep = report(c, test, M)
    assert rep.per_run == {0: 0.2, 1: 0.4}  # the test value is the chosen setting's, not the test best (w = 1)
    assert rep.mean == pytest.approx(0.3) and rep.se == pytest.approx(0.1)
    assert rep.rows[1]["seed"] == 0 and rep.setting["guidance"] == 2.0


def test_a_setting_on_only_some_runs_is_no_candidate():
    # w = 5 scores 0.99 on run 1 alone; with every_run=False the runs of its group are still both
    runs = {0: VAL[0], 1: VAL[1] + [row(w=5.0, value=0.99)]}
    for every in (True, False):
        (c,) = select(runs, M, every_run=every)
        assert c.setting["guidance"] == 2.0
    # a group only one run has: every_run=True refuses it, every_run=False chooses on that run
    runs[1].append(row(solver="midpoint", w=1.0, value=0.5))
    with pytest.raises(MissingCell, match=r"solver=midpoint: no setting measured on every run \(run 0: 0 settings, "
                                          r"run 1: 1 settings\)"):
        select(runs, M, group_by=("solver",))
    assert [c.group["solver"] for c in select(runs, M, group_by=("solver",), missing="skip")] == ["euler"]
    mid = select(runs, M, group_by=("solver",), every_run=False)[1]
    assert mid.group == {"solver": "midpoint"} and mid.runs == (1,)


@pytest.mark.parametrize("order, w", [((1.0, 2.0), 1.0), ((2.0, 1.0), 2.0)])
def test_a_tie_goes_to_the_setting_seen_first(order, w):
    runs = {0: [row(w=x, value=0.5) for x in order], 1: [row(w=x, value=0.25) for x in order]}
    (c,) = select(runs, M)
    assert c.setting["guidance"] == w and c.candidates == 2


def test_nan_is_never_the_best():
    runs = {0: [row(w=1.0, value=float("nan")), row(w=2.0, value=0.1)]}
    for maximize in (True, False):
        assert select(runs, M, maximize=maximize)[0].setting["guidance"] == 2.0


def test_groups_choose_apart_and_a_group_field_outside_the_setting_keeps_rows_apart():
    # per (solver, steps); and per mode, a field of the task's, not the spec's (same setting, two modes)
    runs = {0: [row("euler", 10, 1.0, value=0.2), row("euler", 10, 2.0, value=0.3),
                row("ancestral", 10, 1.0, 0.5, value=0.6), row("ancestral", 10, 1.0, 0.25, value=0.4),
                row("euler", 20, 1.0, value=0.5), row("euler", 20, 2.0, value=0.1)]}
    got = {(c.group["solver"], c.group["steps"]): (c.setting["guidance"], c.setting["temperature"])
           for c in select(runs, M, group_by=("solver", "steps"))}
    assert got == {("euler", 10): (2.0, None), ("ancestral", 10): (1.0, 0.5), ("euler", 20): (1.0, None)}
    (best,) = select(runs, M, group_by=("steps",), where={"steps": 10})  # the sampler too is chosen
    assert best.setting["solver"] == "ancestral"
    modes = {0: [row(w=1.0, value=0.1, mode="a"), row(w=2.0, value=0.2, mode="a"),
                 row(w=1.0, value=0.9, mode="b"), row(w=2.0, value=0.3, mode="b")]}
    chosen = select(modes, M, group_by=("mode",), maximize=False)
    assert [(c.group["mode"], c.setting["guidance"]) for c in chosen] == [("a", 1.0), ("b", 2.0)]
    test = {0: [row(w=1.0, value=0.7, mode="b", seed=0), row(w=1.0, value=0.4, mode="a", seed=0)]}
    assert report(chosen[0], test, M).mean == 0.4  # the mode's own test row


# --- keyed on every spec field ------------------------------------------------------------------------------------

def test_the_setting_is_every_spec_field_but_the_seed():
    from gf.sampling import spec_field_names

    assert setting_fields() == tuple(f for f in spec_field_names() if f != "seed")
    assert "time_grid" in setting_fields() and "temperature" in setting_fields()
    s = dict(setting_of(row()))
    assert s["time_grid"] == "uniform"  # a row without it is on the uniform grid
    assert s["sde_norm"] is None  # an option its sampler does not read


def test_time_grid_separates_settings_and_absent_means_uniform():
    # run 0's uniform row has no time_grid field (rows before the field), run 1's names it: one setting
    runs = {0: [row(w=2.0, value=0.30), row(w=2.0, value=0.50, time_grid="sway:-1")],
            1: [row(w=2.0, value=0.40, time_grid="uniform"), row(w=2.0, value=0.20, time_grid="sway:-1")]}
    found = {c.setting["time_grid"]: sorted(c.values(M)) for c in cells(runs)}
    assert found == {"uniform": [0.30, 0.40], "sway:-1": [0.20, 0.50]}
    (c,) = select(runs, M)  # uniform (0.30 + 0.40) / 2 = 0.35, sway (0.50 + 0.20) / 2 = 0.35: a tie, the first seen
    assert c.setting["time_grid"] == "uniform" and c.candidates == 2
    runs[1][1][M] = 0.25  # sway: 0.375
    (c,) = select(runs, M)
    assert c.setting["time_grid"] == "sway:-1" and c.validation_mean == pytest.approx(0.375)
    # the test row of its grid, not the other grid's with the same w
    test = {r: [row(w=2.0, value=0.9, seed=0), row(w=2.0, value=0.1 * (r + 1), seed=0, time_grid="sway:-1")]
            for r in (0, 1)}
    assert report(c, test, M).per_run == {0: 0.1, 1: 0.2}


def test_a_partial_setting_that_names_two_rows_says_which_field_tells_them_apart():
    test = {0: [row(w=2.0, value=0.9, seed=0), row(w=2.0, value=0.1, seed=0, time_grid="sway:-1")]}
    with pytest.raises(ValueError, match="2 test rows of solver=euler steps=10 guidance=2.0.*differ in time_grid"):
        report({"solver": "euler", "steps": 10, "guidance": 2.0}, test, M)
    assert report({"solver": "euler", "guidance": 2.0, "time_grid": "uniform"}, test, M).mean == 0.9


def test_two_rows_of_one_cell_in_a_run_are_an_error_naming_what_differs():
    runs = {0: [row(w=2.0, value=0.3, vocoder="griffinlim"), row(w=2.0, value=0.4, vocoder="griffinlim:32")]}
    with pytest.raises(ValueError, match=r"run 0 has two rows of solver=euler steps=10 guidance=2.0 .*vocoder"):
        select(runs, M)
    assert select(runs, M, where={"vocoder": "griffinlim"})[0].validation_mean == 0.3


@pytest.mark.parametrize("old, new, kept", [
    ({}, {"code_sha": "b"}, 0.4),                      # a row from before code_sha, measured again: the new one
    ({"code_sha": "a"}, {"code_sha": "b"}, 0.4),       # from other code: the later one
    ({"code_sha": "b"}, {}, 0.3),                      # the one that records its code
])
def test_a_cell_measured_again_by_other_code_gives_one_row(old, new, kept):
    """A resumed run recomputes rows of other code under a new key and the table keeps the earlier row too."""
    runs = {0: [row(w=2.0, value=0.3, **old), row(w=2.0, value=0.4, **new)]}
    assert select(runs, M)[0].validation_mean == kept


# --- splits, missing cells, other K -------------------------------------------------------------------------------

def test_where_tells_validation_from_test_rows_in_one_table():
    # RL: episode seed 1 validation, 0 test, in the same table; replanning a task field to hold fixed
    table = {0: [row(w=1.0, value=0.2, seed=1, replan_every=4), row(w=2.0, value=0.1, seed=1, replan_every=4),
                 row(w=2.0, value=0.9, seed=1, replan_every=1),
                 row(w=1.0, value=0.7, seed=0, replan_every=4), row(w=2.0, value=0.8, seed=0, replan_every=4)]}
    (c,) = select(table, M, where={"seed": 1, "replan_every": 4})
    assert c.setting["guidance"] == 1.0
    assert report(c, table, M, where={"seed": 0, "replan_every": 4}).mean == 0.7


def test_a_missing_test_cell_is_an_error_naming_the_cell_and_the_run():
    (c,) = select(VAL, M)
    test = {0: [row(w=2.0, value=0.2, seed=0)], 1: [row(w=1.0, value=0.2, seed=0)]}
    with pytest.raises(MissingCell, match=r"no test row of solver=euler steps=10 guidance=2.0 .* in run 1"):
        report(c, test, M)
    with pytest.raises(MissingCell, match="in run 1"):
        report(c, {0: test[0]}, M)  # the run has no test table at all
    with pytest.raises(KeyError, match="no metric 'wer'"):
        select(VAL, "wer")


@pytest.mark.parametrize("k, chosen_at", [(1, 10), (20, 10), (31, 10), (32, 100), (50, 100), (1000, 100)])
def test_nearest_validated_k_in_log_k(k, chosen_at):
    # |log 31 - log 10| = 1.131 < |log 31 - log 100| = 1.171; at 32: 1.163 > 1.139
    choices = [{"method": "m", "steps": 10, "w": 1}, {"method": "m", "steps": 100, "w": 2},
               {"method": "other", "steps": 30, "w": 3}]
    assert nearest(choices, "steps", k, where={"method": "m"})["steps"] == chosen_at
    assert nearest(choices, "steps", k, where={"method": "none"}) is None


def test_report_at_another_k_overrides_the_chosen_steps():
    (c,) = select(VAL, M)  # chosen at K = 10
    test = {r: [row(k=100, w=2.0, value=0.5 + r / 10, seed=0)] for r in (0, 1)}
    rep = report(c, test, M, steps=100)
    assert rep.setting["steps"] == 100 and rep.mean == pytest.approx(0.55)


# --- gf select -----------------------------------------------------------------------------------------------------

def _table(path, rows):
    path.write_text(json.dumps(rows))
    return str(path.with_suffix(""))


def test_gf_select_chooses_per_group_reports_on_test_and_writes_the_table(tmp_path, capsys):
    # two training seeds (weights a, b); TTS-like: split val / test, minimize WER, a choice per mode
    val = [row(w=w, value=v, seed=0, split="val", mode=m, weights_sha256=h)
           for h, per in (("a", (0.5, 0.4, 0.8, 0.9)), ("b", (0.7, 0.5, 0.6, 0.9)))
           for (m, w), v in zip((("t", 1.0), ("t", 2.0), ("c", 1.0), ("c", 2.0)), per)]
    test = [row(w=w, value=v, seed=0, split="test", mode=m, weights_sha256=h)
            for h, per in (("a", (0.30, 0.20)), ("b", (0.50, 0.40))) for (m, w), v in zip((("t", 2.0), ("c", 1.0)), per)]
    v, t = _table(tmp_path / "val.json", val), _table(tmp_path / "test.json", test)
    rows = select_main(["--val", v, "--test", t, "--metric", M, "--minimize", "--group-by", "mode",
                        "--out", str(tmp_path / "sel")])
    # t: w=1 (0.5+0.7)/2 = 0.6, w=2 (0.4+0.5)/2 = 0.45 -> 2; c: w=1 0.7, w=2 0.9 -> 1
    assert [(r["mode"], r["guidance"]) for r in rows] == [("t", 2.0), ("c", 1.0)]
    assert rows[0]["validation_mean"] == pytest.approx(0.45) and rows[0]["test_mean"] == pytest.approx(0.4)
    assert rows[0]["test_se"] == pytest.approx(0.1) and rows[1]["test_mean"] == pytest.approx(0.3)
    assert rows[0]["runs"] == 2 and rows[0]["run_ids"] == ["a", "b"]
    out = capsys.readouterr().out
    assert out.splitlines()[0].split()[:4] == ["mode", "solver", "steps", "guidance"]
    assert json.loads((tmp_path / "sel.json").read_text())[1]["test_per_run"] == [0.2, 0.4]
    assert (tmp_path / "sel.csv").is_file()
    select_main(["--val", v, "--metric", M, "--minimize", "--group-by", "mode", "--print", "mode,guidance"])
    assert capsys.readouterr().out == "t 2\nc 1\n"
    with pytest.raises(ValueError, match="holds rows of the val split"):
        select_main(["--val", v, "--test", v, "--metric", M, "--minimize"])
    with pytest.raises(MissingCell, match="no test row of mode=t solver=euler steps=10 guidance=2.0"):
        select_main(["--val", v, "--test", _table(tmp_path / "t2.json", test[1:]), "--metric", M, "--minimize",
                     "--group-by", "mode"])


def test_gf_select_ckpt_keeps_the_rows_of_its_weights(tmp_path, capsys, monkeypatch):
    import gf.evaluation.selection as selection

    # a table with rows of an earlier run at the same path (weights "old") and of this checkpoint's ("new")
    v = _table(tmp_path / "val.json", [row(w=1.0, value=0.9, weights_sha256="old"),
                                       row(w=2.0, value=0.2, weights_sha256="new"),
                                       row(w=3.0, value=0.1, weights_sha256="new")])
    monkeypatch.setattr(selection, "weights_of", lambda ckpt: "new")
    select_main(["--val", v, "--ckpt", "runs/x", "--metric", M, "--maximize", "--print", "guidance,runs"])
    assert capsys.readouterr().out == "2 1\n"  # not the old run's 0.9 at w = 1
    monkeypatch.setattr(selection, "weights_of", lambda ckpt: "other")
    with pytest.raises(MissingCell, match="no rows of the weights of --ckpt runs/x"):
        select_main(["--val", v, "--ckpt", "runs/x", "--metric", M, "--maximize"])


def test_gf_select_is_a_gf_subcommand(tmp_path, capsys):
    from gf.cli import main

    v = _table(tmp_path / "val.json", [row(w=1.0, value=0.1), row(w=2.0, value=0.2)])
    main(["select", "--val", v, "--metric", M, "--maximize", "--print", "guidance", "--where", "seed=1"])
    assert capsys.readouterr().out == "2\n"
    with pytest.raises(SystemExit) as e:
        main(["select", "--val", str(tmp_path / "nothing"), "--metric", M, "--maximize"])
    assert e.value.code == 1 and "nothing.json: no such result table" in capsys.readouterr().err
