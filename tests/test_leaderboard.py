import csv

import numpy as np
import pytest

from offshift.cli import main
from offshift.leaderboard import build_rows, check, write_leaderboard
from offshift.records import DatasetInfo, EvalPoint, RunRecord


def rec(shift, seed, score, *, task="offshift/hopper-medium-v0", algo="bcq", mode="plain", status="completed"):
    point = EvalPoint(step=100, mean_return=10 * score, std_return=0.0, normalized_score=score,
                      returns=(10 * score,), lengths=(1000,))
    return RunRecord(
        run_key=f"k{shift}{seed}{task}{algo}{mode}", group_key="g", algorithm=algo, kind="offline",
        env_id="Hopper-v5", preset="small", shift=shift, shifts=(shift,), terminal_mode=mode, seed=seed,
        dataset=DatasetInfo(dataset_id=task, source=task, checksum="sha256:x", env_id="Hopper-v5",
                            transitions=10, episodes=1),
        curve=(point,), final=point if status == "completed" else None, status=status, steps_done=100,
        command="offshift train ...",
    )


def sweep(scores_by_shift):
    return [rec(b, s, v) for b, vals in scores_by_shift.items() for s, v in enumerate(vals)]


def test_rows_aggregate_known_inputs():
    rows, skipped = build_rows(sweep({0.0: [0, 1, 2, 3], 8.0: [10, 20, 30, 40]}) + [rec(8.0, 9, 0, status="failed")], reps=500)
    assert len(skipped) == 1
    by = {r.key.shift: r for r in rows}
    assert set(by) == {"0", "+8"}
    assert by["+8"].mean[0] == pytest.approx(25.0)
    assert by["+8"].iqm[0] == pytest.approx(25.0)  # middle half of 10,20,30,40
    assert by["+8"].seeds == (0, 1, 2, 3)
    assert by["+8"].p_improve[0] == 1.0  # every +8 run beats every 0 run
    assert by["0"].p_improve is None
    assert by["+8"].mean[1] <= 25.0 <= by["+8"].mean[2]


def test_duplicate_seed_is_an_error():
    from offshift.leaderboard import LeaderboardError

    with pytest.raises(LeaderboardError, match="seed"):
        build_rows([rec(0.0, 1, 1.0), rec(0.0, 1, 2.0)])


def test_write_leaderboard_files(tmp_path):
    rows = write_leaderboard(sweep({0.0: [0, 1, 2], -8.0: [-5, -4, -3], 8.0: [5, 6, 7]}), tmp_path / "lb",
                             title="t", command="offshift leaderboard x", reps=300)
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert "offshift leaderboard x" in md and "Better than b = 0" in md
    assert "interval above 0.5): +8." in md
    assert "Worse (interval below 0.5): -8." in md
    assert (tmp_path / "lb" / "intervals.png").stat().st_size > 1000
    assert (tmp_path / "lb" / "curves.png").stat().st_size > 1000
    table = list(csv.DictReader(open(tmp_path / "lb" / "leaderboard.csv")))
    assert [r["shift"] for r in table] == ["-8", "0", "+8"]  # sorted by shift value
    assert len(rows) == 3


def test_check_passes_and_fails(tmp_path):
    ref = sweep({0.0: [0, 1, 2, 3], 8.0: [10, 11, 12, 13]})
    write_leaderboard(ref, tmp_path / "ref", title="ref", reps=300, plots=False)
    same = check(sweep({0.0: [0, 1, 2, 3], 8.0: [10, 11, 12, 13]}), tmp_path / "ref")
    assert {r.status for r in same} == {"ok"}
    worse = check(sweep({0.0: [0, 1, 2, 3], 8.0: [0, 1, 0, 1]}), tmp_path / "ref")
    assert {r.key.shift: r.status for r in worse} == {"0": "ok", "+8": "regressed"}


def test_cli_leaderboard_and_check(tmp_path, capsys):
    good, bad = tmp_path / "good", tmp_path / "bad"
    for folder, vals in ((good, [10, 11, 12]), (bad, [0, 0, 1])):
        folder.mkdir()
        for r in sweep({0.0: [0, 1, 2], 8.0: vals}):
            r.save(folder / f"{r.run_key}.json")
    assert main(["leaderboard", str(good), "--out", str(tmp_path / "lb"), "--reps", "200", "--no-plots"]) == 0
    assert "offshift leaderboard" in (tmp_path / "lb" / "leaderboard.md").read_text()
    assert main(["check", str(good), "--against", str(tmp_path / "lb")]) == 0
    capsys.readouterr()
    assert main(["check", str(bad), "--against", str(tmp_path / "lb")]) == 1
    err = capsys.readouterr().err
    assert "REGRESSED" in err and "shift=+8" in err


def test_cli_check_missing_reference_exit_2(tmp_path, capsys):
    folder = tmp_path / "r"
    folder.mkdir()
    rec(0.0, 0, 1.0).save(folder / "a.json")
    assert main(["check", str(folder), "--against", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "leaderboard.csv" in err[0]


def test_check_against_its_own_leaderboard_is_ok_despite_csv_rounding(tmp_path):
    """The CSV keeps 2 decimals; a row must not regress (or improve) against its own rounded interval."""
    recs = sweep({0.0: [1.23456], 8.0: [2.34567], -8.0: [0.114, 0.114]})  # one-value intervals: lo == hi == mean
    write_leaderboard(recs, tmp_path / "ref", title="ref", reps=200, plots=False)
    results = check(recs, tmp_path / "ref")
    assert {r.key.shift: r.status for r in results} == {"-8": "ok", "0": "ok", "+8": "ok"}
    # a real drop below the rounded interval still regresses
    worse = check(sweep({0.0: [1.21], 8.0: [2.34567], -8.0: [0.114, 0.114]}), tmp_path / "ref")
    assert {r.key.shift: r.status for r in worse}["0"] == "regressed"


@pytest.mark.parametrize("reps", ["0", "-3"])
def test_cli_leaderboard_bad_reps_is_one_line(tmp_path, capsys, reps):
    from cli_helpers import assert_one_line_error, run_cli

    folder = tmp_path / "r"
    folder.mkdir()
    for r in sweep({0.0: [0, 1], 8.0: [2, 3]}):
        r.save(folder / f"{r.run_key}.json")
    code, _, err = run_cli(["leaderboard", str(folder), "--out", str(tmp_path / "lb"), "--reps", reps], capsys)
    assert_one_line_error(code, err, "leaderboard", "--reps")
    assert not (tmp_path / "lb").exists()


def test_cli_leaderboard_out_is_a_file_is_one_line(tmp_path, capsys):
    from cli_helpers import assert_one_line_error, run_cli

    folder = tmp_path / "r"
    folder.mkdir()
    rec(0.0, 0, 1.0).save(folder / "a.json")
    (tmp_path / "file").write_text("x")
    code, _, err = run_cli(["leaderboard", str(folder), "--out", str(tmp_path / "file"), "--no-plots"], capsys)
    assert_one_line_error(code, err, "leaderboard", "not a folder")


def test_cli_check_malformed_reference_is_one_line(tmp_path, capsys):
    from cli_helpers import assert_one_line_error, run_cli

    folder = tmp_path / "r"
    folder.mkdir()
    rec(0.0, 0, 1.0).save(folder / "a.json")
    write_leaderboard([rec(0.0, 0, 1.0)], tmp_path / "ref", title="ref", reps=100, plots=False)
    csv_path = tmp_path / "ref" / "leaderboard.csv"
    head, row = csv_path.read_text().splitlines()
    cells = row.split(",")
    cells[head.split(",").index("mean_lo")] = "oops"
    csv_path.write_text(head + "\n" + ",".join(cells) + "\n")
    code, _, err = run_cli(["check", str(folder), "--against", str(tmp_path / "ref")], capsys)
    assert_one_line_error(code, err, "check", "line 2: mean_lo must be a number")


def test_one_seed_is_never_called_better_or_worse():
    """A single seed's bootstrap interval is one point: the verdict must not read it as evidence."""
    from offshift.leaderboard import verdict

    one, _ = build_rows(sweep({0.0: [1], 8.0: [5], -8.0: [0]}), reps=200)
    text = verdict(one)
    assert "Not judged (fewer than 2 seeds here or in the baseline): -8, +8." in text
    assert "Better than b = 0 (P(>0) interval above 0.5): none." in text and "Worse (interval below 0.5): none." in text
    two, _ = build_rows(sweep({0.0: [1, 2], 8.0: [5, 6]}), reps=200)
    assert "Not judged" not in verdict(two) and "interval above 0.5): +8." in verdict(two)
    mixed, _ = build_rows(sweep({0.0: [1, 2], 8.0: [5, 6], -8.0: [0]}), reps=200)
    assert verdict(mixed).startswith("Not judged (fewer than 2 seeds here or in the baseline): -8. "
                                     "Better than b = 0 (P(>0) interval above 0.5): +8.")


def test_baseline_algorithm_compares_across_algorithms(tmp_path):
    """--baseline td3: every row of the same task is compared with td3's b = 0 row."""
    recs = ([rec(0.0, s, v, algo="td3") for s, v in enumerate([1, 2, 3])]
            + [rec(0.0, s, v, algo="ensemble-td3") for s, v in enumerate([0, 1, 2])]
            + [rec(0.5, s, v, algo="rrs") for s, v in enumerate([10, 11, 12])]
            + [rec(0.0, s, v, algo="td3", task="offshift/walker-v0") for s, v in enumerate([5, 6, 7])])
    rows, _ = build_rows(recs, reps=300, baseline="td3")
    by = {(r.key.task, r.key.algorithm): r for r in rows}
    assert by[("offshift/hopper-medium-v0", "rrs")].p_improve[0] == 1.0  # every rrs run beats every td3 run
    assert by[("offshift/hopper-medium-v0", "ensemble-td3")].p_improve[0] == pytest.approx(2 / 9)  # 1 win + 2 ties (half each) of 9 pairs
    assert by[("offshift/hopper-medium-v0", "td3")].p_improve is None
    assert by[("offshift/walker-v0", "td3")].p_improve is None  # another task: its own baseline
    # without a baseline, rows only meet their own algorithm's b = 0 (rrs has none)
    rows0, _ = build_rows(recs, reps=300)
    assert {(r.key.algorithm, r.p_improve is None) for r in rows0 if r.key.task.endswith("hopper-medium-v0")} == {
        ("td3", True), ("ensemble-td3", True), ("rrs", True)}
    write_leaderboard(recs, tmp_path / "lb", title="t", command="c", reps=300, baseline="td3", plots=False)
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert "| algorithm | shift |" in md and "Better than td3 (b = 0) (P(>base) interval above 0.5): rrs +0.5." in md
    table = list(csv.DictReader(open(tmp_path / "lb" / "leaderboard.csv")))
    assert {r["compared_with"] for r in table} == {"td3 b=0"}


def test_baseline_without_its_rows_is_one_line(tmp_path, capsys):
    from offshift.leaderboard import LeaderboardError

    with pytest.raises(LeaderboardError, match="--baseline sac: no completed b = 0 run of that algorithm"):
        build_rows([rec(0.0, 0, 1.0, algo="td3")], baseline="sac")


def test_decimals_follow_the_scale_of_the_table():
    from offshift.leaderboard import _decimals, _fmt_ci

    assert _decimals([35.6, 19.1, 2.0]) == 1  # normalized scores
    assert _decimals([-200.0, -176.3]) == 1  # MountainCar returns
    assert _decimals([8.5, 6.4]) == 2
    assert _decimals([0.96, 0.99, 0.1]) == 3  # MiniGrid returns: one decimal would print both as 1.0
    assert _decimals([0.006, 0.0]) == 3 and _decimals([0.0, float("nan")]) == 1
    assert _fmt_ci((0.964, 0.951, 0.975), 2) == "0.96 [0.95, 0.97]"
