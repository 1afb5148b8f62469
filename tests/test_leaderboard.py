import csv
import json
import math

import numpy as np
import pytest

from offshift.cli import main
from offshift.leaderboard import LeaderboardError, build_aggregates, build_rows, check, write_leaderboard
from offshift.records import DatasetInfo, EvalPoint, RunRecord, TrainEpisode

REFS = {"min_score": 0.0, "max_score": 1000.0, "source": "test"}


def rec(shift, seed, score, *, task="offshift/hopper-medium-v0", algo="bcq", mode="plain", status="completed",
        train=(), env_steps=0, kind="offline"):
    """A record whose normalized score is ``score`` (raw return 10·score against references 0..1000)."""
    point = EvalPoint(step=100, mean_return=10.0 * score, std_return=0.0, normalized_score=float(score),
                      returns=(10.0 * score,), lengths=(1000,))
    return RunRecord(
        run_key=f"k{shift}{seed}{task}{algo}{mode}", group_key="g", algorithm=algo, kind=kind,
        env_id="Hopper-v5", preset="small", shift=shift, shifts=(shift,), terminal_mode=mode, seed=seed,
        dataset=DatasetInfo(dataset_id=task, source=task, checksum="sha256:x", env_id="Hopper-v5",
                            transitions=10, episodes=1),
        references=REFS, curve=(point,), final=point if status == "completed" else None, status=status,
        steps_done=100, command="offshift train ...", train_episodes=tuple(train), env_steps=env_steps,
    )


def sweep(scores_by_shift, **kw):
    return [rec(b, s, v, **kw) for b, vals in scores_by_shift.items() for s, v in enumerate(vals)]


def save_all(folder, records):
    folder.mkdir(parents=True, exist_ok=True)
    for r in records:
        r.save(folder / f"{r.run_key}.json")
    return folder


def test_rows_aggregate_known_inputs():
    rows, skipped = build_rows(sweep({0.0: [0, 1, 2, 3], 8.0: [10, 20, 30, 40]}) + [rec(8.0, 9, 0, status="failed")])
    assert len(skipped) == 1
    by = {r.key.shift: r for r in rows}
    assert set(by) == {"0", "+8"}
    assert by["+8"].mean[0] == pytest.approx(25.0)
    assert by["+8"].mean[1] == pytest.approx(25.0 - 3.182446305284263 * np.std([10, 20, 30, 40], ddof=1) / 2)  # t_{3}
    assert by["+8"].iqm == pytest.approx(25.0)  # middle half of 10,20,30,40
    assert by["+8"].seeds == (0, 1, 2, 3)
    assert by["+8"].paired.n == 4 and by["+8"].paired.diff[0] == pytest.approx(23.5)  # pairs (10-0, 20-1, ...)
    assert by["+8"].p_improve == 1.0  # descriptive: every +8 run beats every 0 run
    assert by["+8"].verdict == "not judged: n < 5"  # four pairs: no verdict, whatever the gap
    assert by["0"].paired is None and by["0"].verdict == "baseline"


def test_iqm_only_from_four_seeds():
    rows, _ = build_rows(sweep({0.0: [0, 1, 2], 8.0: [1, 2, 3, 100]}))
    by = {r.key.shift: r for r in rows}
    assert by["0"].iqm is None and by["+8"].iqm == pytest.approx(2.5)


def test_duplicate_seed_is_an_error():
    with pytest.raises(LeaderboardError, match="seed"):
        build_rows([rec(0.0, 1, 1.0), rec(0.0, 1, 2.0)])


def test_verdicts_are_paired_exact_and_holm_adjusted():
    rng = np.random.default_rng(0)
    base = rng.normal(50, 20, size=8)  # seed effects far larger than the shift's effect
    recs = sweep({0.0: list(base), 8.0: list(base + 1.0), -8.0: list(base - 1.0),
                  1.0: list(base + np.array([0.5, -0.4] * 4))})
    rows, _ = build_rows(recs)
    by = {r.key.shift: r for r in rows}
    # every pair moves by exactly +1 (-1): p = 2/2^8 = 0.0078 each, Holm over 3 cells -> 0.0234 <= 0.05
    assert by["+8"].paired.p == pytest.approx(2 / 256) and by["+8"].verdict == "better"
    assert by["-8"].verdict == "worse" and by["+8"].p_holm == pytest.approx(3 * 2 / 256)
    assert by["+1"].verdict == "no difference shown"
    # unpaired, the same numbers are indistinguishable: the descriptive P(>0) is near 0.5
    assert 0.4 < by["+8"].p_improve < 0.65
    # five seeds can never give a verdict: the smallest exact p is 2/32 = 0.0625
    five, _ = build_rows(sweep({0.0: [0, 1, 2, 3, 4], 8.0: [10, 11, 12, 13, 14]}))
    assert {r.key.shift: r.verdict for r in five} == {"0": "baseline", "+8": "no difference shown"}


def test_eight_of_nine_wins_from_three_seeds_is_not_a_verdict():
    rows, _ = build_rows(sweep({0.0: [1.0, 2.0, 3.0], 8.0: [2.5, 3.5, 4.5]}))
    r = {r.key.shift: r for r in rows}["+8"]
    assert r.p_improve == pytest.approx(8 / 9) and r.verdict == "not judged: n < 5"


def test_write_leaderboard_files(tmp_path):
    base = [0, 5, 10, 15, 20, 25, 30, 35]
    rows = write_leaderboard(sweep({0.0: base, -8.0: [b - 3 for b in base], 8.0: [b + 3 for b in base]}),
                             tmp_path / "lb", title="t", command="offshift leaderboard x", reps=300)
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert "offshift leaderboard x" in md and "Better than b = 0 (Holm p <= 0.05): +8." in md
    assert "Worse: -8." in md and "| **+8** |" in md and "| _-8_ |" in md
    assert "sign-flip" in md and "Holm" in md and "**metric**: eval" in md
    for name in ("intervals.png", "curves.png", "aggregates.png", "profiles.png"):
        assert (tmp_path / "lb" / name).stat().st_size > 1000, name
    with open(tmp_path / "lb" / "leaderboard.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["shift"] for r in table] == ["-8", "0", "+8"]  # sorted by shift value
    assert [r["verdict"] for r in table] == ["worse", "baseline", "better"]
    assert len(rows) == 3
    with open(tmp_path / "lb" / "aggregates.csv") as f:
        agg = list(csv.DictReader(f))
    assert [a["shift"] for a in agg] == ["-8", "0", "+8"] and agg[0]["runs"] == "8"


def test_shift_colours_and_legend_order_are_numeric():
    from offshift.leaderboard import _shift_order, shift_colours

    labels = ["+1", "+20", "+50", "+8", "-8", "0", "{-0.5,0,+0.5}"]
    assert _shift_order(labels) == ["-8", "0", "+1", "+8", "+20", "+50", "{-0.5,0,+0.5}"]
    c = shift_colours(labels)
    assert c["0"] == (0.0, 0.0, 0.0, 1.0)
    assert c["-8"][2] > c["-8"][0] and c["+8"][0] > c["+8"][2]  # blue below 0, red above
    assert shift_colours(["+8", "0"])["+8"] == shift_colours(["0", "+8"])["+8"]


def test_aggregates_across_tasks():
    recs = (sweep({0.0: [10, 20, 30], 8.0: [20, 30, 40]}, task="offshift/a-v0")
            + sweep({0.0: [50, 60, 70, 80], 8.0: [60, 70, 80, 90]}, task="offshift/b-v0"))
    rows, _ = build_rows(recs)
    aggs = {a.shift: a for a in build_aggregates(rows, reps=500)}
    a = aggs["+8"]
    assert a.tasks == ("offshift/a-v0", "offshift/b-v0") and a.runs == (3, 4)
    assert a.mean[0] == pytest.approx((30 + 75) / 2)
    assert a.gap[0] == pytest.approx(100 - (30 + 75) / 2)
    assert a.p_improve[0] == pytest.approx((7 / 9 + 11.5 / 16) / 2)  # ties count one half
    assert aggs["0"].p_improve is None


def test_scores_are_recomputed_and_impossible_values_rejected(tmp_path):
    good = rec(0.0, 0, 5.0)
    assert build_rows([good])[0][0].scores[0] == pytest.approx(5.0)  # 100 * (50 - 0) / 1000
    d = good.to_dict()
    d["final"]["normalized_score"] = 1e308
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    from offshift.leaderboard import load_with_sources

    recs, sources = load_with_sources([path])
    with pytest.raises(LeaderboardError, match=r"bad\.json: field final\.normalized_score = 1e\+308 disagrees"):
        build_rows(recs, sources=sources)
    d["final"]["normalized_score"] = 5.0
    d["final"]["returns"] = ["inf"]
    path.write_text(json.dumps(d))
    recs, sources = load_with_sources([path])
    with pytest.raises(LeaderboardError, match=r"bad\.json: field final\.returns\[\] is inf"):
        build_rows(recs, sources=sources)
    d["final"]["returns"] = [50.0]
    d["final"]["mean_return"] = 7.0
    path.write_text(json.dumps(d))
    recs, sources = load_with_sources([path])
    with pytest.raises(LeaderboardError, match="final.mean_return = 7.0 is not the mean"):
        build_rows(recs, sources=sources)


def test_cli_leaderboard_rejects_a_broken_record_in_one_line(tmp_path, capsys):
    from cli_helpers import assert_one_line_error, run_cli

    folder = save_all(tmp_path / "r", sweep({0.0: [1, 2], 8.0: [2, 3]}))
    d = rec(8.0, 7, 1.0).to_dict()
    d["final"]["normalized_score"] = 1e308
    (folder / "zz.json").write_text(json.dumps(d))
    code, _, err = run_cli(["leaderboard", str(folder), "--out", str(tmp_path / "lb"), "--no-plots"], capsys)
    assert_one_line_error(code, err, "leaderboard", "zz.json: field final.normalized_score")


def test_names_are_escaped_in_markdown(tmp_path):
    evil = "bcq\n# Injected heading <script>alert(1)</script> | x"
    write_leaderboard(sweep({0.0: [1, 2], 8.0: [2, 3]}, algo=evil), tmp_path / "lb", title="t <b>", reps=100,
                      plots=False, summary="fine **bold** <img src=x>")
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert "<script>" not in md and "<img" not in md and "<b>" not in md
    assert "\n# Injected" not in md and "&lt;script&gt;" in md and "\\| x" in md
    assert "**bold**" in md  # a summary keeps its Markdown


def _train(values, env_steps=1000):
    """Training episodes ending at evenly spaced steps, the last ones inside the final 10 %."""
    steps = np.linspace(100, env_steps, len(values)).astype(int)
    return [TrainEpisode(step=int(s), episode_return=float(v), length=10) for s, v in zip(steps, values)]


def test_metric_train_scores_the_last_tenth_of_training(tmp_path):
    recs = [rec(0.0, s, 1.0, kind="online", env_steps=1000, train=_train([0, 0, 0, 0, 5.0 + s, 7.0 + s]))
            for s in range(2)]
    # episodes end at steps 100, 280, 460, 640, 820, 1000: only the one at 1000 is after step 900
    rows, _ = build_rows(recs, metric="train")
    assert list(rows[0].scores) == [7.0, 8.0] and rows[0].metric == "raw_return" and rows[0].score_from == "train"
    write_leaderboard(recs, tmp_path / "lb", title="t", metric="train", reps=100)
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert "**metric**: train -- the mean raw return of the training episodes that ended in the last 10%" in md
    with open(tmp_path / "lb" / "leaderboard.csv") as f:
        assert list(csv.DictReader(f))[0]["score_from"] == "train"
    none_late = rec(0.0, 5, 1.0, kind="online", env_steps=1000,
                    train=[TrainEpisode(step=500, episode_return=1.0, length=5)])
    with pytest.raises(LeaderboardError,
                       match=r"x\.json: no training episode ended in the last 10% .*after step 900 of 1000"):
        build_rows([none_late], metric="train", sources=["x.json"])
    with pytest.raises(LeaderboardError, match="needs training episodes"):
        build_rows([rec(0.0, 0, 1.0)], metric="train")


def test_check_uses_the_reference_metric(tmp_path, capsys):
    recs = [rec(0.0, s, 1.0, kind="online", env_steps=1000, train=_train([0, 0, 3.0])) for s in range(3)]
    write_leaderboard(recs, tmp_path / "ref", title="ref", metric="train", reps=100, plots=False)
    report = check(recs, tmp_path / "ref", exact=True)
    assert report.metric == "train" and {r.status for r in report.results} == {"ok"}
    # the same runs with a different training tail regress, although their evaluation is unchanged
    worse = [rec(0.0, s, 1.0, kind="online", env_steps=1000, train=_train([0, 0, 1.0])) for s in range(3)]
    assert {r.status for r in check(worse, tmp_path / "ref").results} == {"regressed"}


def test_check_passes_and_fails(tmp_path):
    ref = sweep({0.0: [0, 1, 2, 3], 8.0: [10, 11, 12, 13]})
    write_leaderboard(ref, tmp_path / "ref", title="ref", reps=300, plots=False)
    same = check(sweep({0.0: [0, 1, 2, 3], 8.0: [10, 11, 12, 13]}), tmp_path / "ref", exact=True)
    assert {r.status for r in same.results} == {"ok"} and not same.problems
    worse = check(sweep({0.0: [0, 1, 2, 3], 8.0: [0, 1, 0, 1]}), tmp_path / "ref")
    assert {r.key.shift: r.status for r in worse.results} == {"0": "ok", "+8": "regressed"}
    # inside the interval but not the same numbers: only the exact check notices
    nudged = check(sweep({0.0: [0, 1, 2, 3.01], 8.0: [10, 11, 12, 13]}), tmp_path / "ref", exact=True)
    assert {r.key.shift: r.status for r in nudged.results} == {"0": "differs", "+8": "ok"}
    assert "seed 3" in [r for r in nudged.results if r.status == "differs"][0].line()


def test_cli_leaderboard_and_check(tmp_path, capsys):
    good = save_all(tmp_path / "good", sweep({0.0: [0, 1, 2], 8.0: [10, 11, 12]}))
    bad = save_all(tmp_path / "bad", sweep({0.0: [0, 1, 2], 8.0: [0, 0, 1]}))
    assert main(["leaderboard", str(good), "--out", str(tmp_path / "lb"), "--reps", "200", "--no-plots"]) == 0
    assert "offshift leaderboard" in (tmp_path / "lb" / "leaderboard.md").read_text()
    assert main(["check", str(good), "--against", str(tmp_path / "lb"), "--exact"]) == 0
    capsys.readouterr()
    assert main(["check", str(bad), "--against", str(tmp_path / "lb")]) == 1
    err = capsys.readouterr().err
    assert "REGRESSED" in err and "shift=+8" in err


@pytest.mark.parametrize("case", ["empty", "all-failed", "disjoint", "missing"])
def test_cli_check_fails_when_there_is_nothing_to_compare(tmp_path, capsys, case):
    ref = save_all(tmp_path / "refruns", sweep({0.0: [0, 1, 2], 8.0: [10, 11, 12]}))
    assert main(["leaderboard", str(ref), "--out", str(tmp_path / "lb"), "--reps", "100", "--no-plots"]) == 0
    res = tmp_path / "res"
    res.mkdir()
    if case == "all-failed":
        save_all(res, [rec(b, s, 0, status="failed") for b in (0.0, 8.0) for s in range(3)])
    elif case == "disjoint":
        save_all(res, sweep({0.0: [0, 1, 2], 8.0: [10, 11, 12]}, task="offshift/other-v0"))
    elif case == "missing":
        save_all(res, sweep({0.0: [0, 1, 2]}))
    capsys.readouterr()
    assert main(["check", str(res), "--against", str(tmp_path / "lb")]) == 1
    err = capsys.readouterr().err
    expect = {"empty": "no run records", "all-failed": "all 6 run records are failed",
              "disjoint": "matches one of the 2",
              "missing": "MISSING"}[case]
    assert expect in err, err
    if case == "missing":
        assert main(["check", str(res), "--against", str(tmp_path / "lb"), "--allow-missing"]) == 0


def test_cli_check_missing_reference_exit_2(tmp_path, capsys):
    folder = save_all(tmp_path / "r", [rec(0.0, 0, 1.0)])
    assert main(["check", str(folder), "--against", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "leaderboard.csv" in err[0]


def test_check_against_its_own_leaderboard_is_ok_despite_csv_rounding(tmp_path):
    """The CSV rounds means; a row must not regress (or improve) against its own rounded interval."""
    recs = sweep({0.0: [1.23456789], 8.0: [2.34567891], -8.0: [0.114, 0.114]})  # one seed: no interval
    write_leaderboard(recs, tmp_path / "ref", title="ref", reps=200, plots=False)
    results = check(recs, tmp_path / "ref", exact=True).results
    assert {r.key.shift: r.status for r in results} == {"-8": "ok", "0": "ok", "+8": "ok"}
    worse = check(sweep({0.0: [1.21], 8.0: [2.34567891], -8.0: [0.114, 0.114]}), tmp_path / "ref").results
    assert {r.key.shift: r.status for r in worse}["0"] == "regressed"


@pytest.mark.parametrize("reps", ["0", "-3"])
def test_cli_leaderboard_bad_reps_is_one_line(tmp_path, capsys, reps):
    from cli_helpers import assert_one_line_error, run_cli

    folder = save_all(tmp_path / "r", sweep({0.0: [0, 1], 8.0: [2, 3]}))
    code, _, err = run_cli(["leaderboard", str(folder), "--out", str(tmp_path / "lb"), "--reps", reps], capsys)
    assert_one_line_error(code, err, "leaderboard", "--reps")
    assert not (tmp_path / "lb").exists()


def test_cli_leaderboard_seeds_reads_only_those_seeds(tmp_path, capsys):
    """--seeds 0-1: a seed-major sweep part-way into seed 2 still gives a board of seeds 0 and 1."""
    from cli_helpers import assert_one_line_error, run_cli

    folder = save_all(tmp_path / "r", sweep({0.0: [0, 1, 9], 8.0: [2, 3]}))  # seed 2 has only b = 0
    code, out, _ = run_cli(["leaderboard", str(folder), "--out", str(tmp_path / "lb"), "--seeds", "0-1",
                            "--reps", "100", "--no-plots"], capsys)
    assert code == 0 and "from 4 records" in out
    with open(tmp_path / "lb" / "leaderboard.csv") as f:
        assert {r["shift"]: r["seed_list"] for r in csv.DictReader(f)} == {"0": "0 1", "+8": "0 1"}
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert "- **seeds**: 0 1\n" in md and "1 of other seeds not read (--seeds)" in md
    for bad, match in (("0-x", "--seeds: '0-x' is not a seed"), ("-1", "--seeds: '-1' is not a seed"),
                       ("3-1", "'3-1' is an empty range"), ("5,6", "--seeds 5,6: no run record of those seeds")):
        code, _, err = run_cli(["leaderboard", str(folder), "--out", str(tmp_path / "bad"), "--seeds", bad], capsys)
        assert_one_line_error(code, err, "leaderboard", match)
        assert not (tmp_path / "bad").exists()


def test_cli_leaderboard_out_is_a_file_is_one_line(tmp_path, capsys):
    from cli_helpers import assert_one_line_error, run_cli

    folder = save_all(tmp_path / "r", [rec(0.0, 0, 1.0)])
    (tmp_path / "file").write_text("x")
    code, _, err = run_cli(["leaderboard", str(folder), "--out", str(tmp_path / "file"), "--no-plots"], capsys)
    assert_one_line_error(code, err, "leaderboard", "not a folder")


def test_cli_check_malformed_reference_is_one_line(tmp_path, capsys):
    from cli_helpers import assert_one_line_error, run_cli

    folder = save_all(tmp_path / "r", [rec(0.0, 0, 1.0), rec(0.0, 1, 2.0)])
    write_leaderboard([rec(0.0, 0, 1.0), rec(0.0, 1, 2.0)], tmp_path / "ref", title="ref", reps=100, plots=False)
    csv_path = tmp_path / "ref" / "leaderboard.csv"
    with open(csv_path) as f:
        rows = list(csv.reader(f))
    rows[1][rows[0].index("mean_lo")] = "oops"
    with open(csv_path, "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)
    code, _, err = run_cli(["check", str(folder), "--against", str(tmp_path / "ref")], capsys)
    assert_one_line_error(code, err, "check", "line 2: mean_lo must be a number")


def test_one_seed_is_never_called_better_or_worse():
    from offshift.leaderboard import verdict

    one, _ = build_rows(sweep({0.0: [1], 8.0: [5], -8.0: [0]}))
    text = verdict(one)
    assert "Not judged (n < 5 seed pairs): -8, +8." in text
    assert "Better than b = 0 (Holm p <= 0.05): none." in text and "Worse: none." in text


def test_baseline_algorithm_compares_across_algorithms(tmp_path):
    """--baseline td3: every row of the same task is compared with td3's b = 0 row, seed by seed."""
    seeds = range(7)  # 7 pairs: p = 2/128 per cell, Holm over the 2 judged cells 0.031
    recs = ([rec(0.0, s, 10 + s, algo="td3") for s in seeds]
            + [rec(0.0, s, 10 + s + 0.5 * (-1) ** s, algo="ensemble-td3") for s in seeds]
            + [rec(0.5, s, 20 + s, algo="rrs") for s in seeds]
            + [rec(0.0, s, 5 + s, algo="td3", task="offshift/walker-v0") for s in seeds])
    rows, _ = build_rows(recs, baseline="td3")
    by = {(r.key.task, r.key.algorithm): r for r in rows}
    rrs = by[("offshift/hopper-medium-v0", "rrs")]
    assert rrs.p_improve == 1.0 and rrs.paired.diff[0] == pytest.approx(10.0) and rrs.verdict == "better"
    assert by[("offshift/hopper-medium-v0", "ensemble-td3")].verdict == "no difference shown"
    assert by[("offshift/hopper-medium-v0", "td3")].verdict == "baseline"
    assert by[("offshift/walker-v0", "td3")].verdict == "baseline"  # another task: its own baseline
    rows0, _ = build_rows(recs)  # without a baseline, rows only meet their own algorithm's b = 0 (rrs has none)
    assert by and {r.verdict for r in rows0 if r.key.algorithm == "rrs"} == {"no baseline"}
    write_leaderboard(recs, tmp_path / "lb", title="t", command="c", reps=300, baseline="td3")
    md = (tmp_path / "lb" / "leaderboard.md").read_text()
    assert "| algorithm | shift |" in md and "Better than td3 (b = 0) (Holm p <= 0.05): rrs +0.5." in md
    with open(tmp_path / "lb" / "leaderboard.csv") as f:
        table = list(csv.DictReader(f))
    assert {r["compared_with"] for r in table} == {"td3 b=0"}


def test_an_all_zero_critic_set_is_a_baseline():
    """Ensemble TD3's shifts {0,0,0} are b = 0: --baseline ensemble-td3 compares RRS with it, and
    without --baseline it is its own algorithm's baseline; RRS's {-0.5,0,+0.5} is not one."""
    import dataclasses

    seeds = range(7)
    def k3(algo, shifts, score):
        return [dataclasses.replace(rec(0.0, s, score + s, algo=algo), shift=None, shifts=shifts) for s in seeds]

    ens, rrs = k3("ensemble-td3", (0.0, 0.0, 0.0), 10), k3("rrs", (-0.5, 0.0, 0.5), 20)
    rows, _ = build_rows(ens + rrs, baseline="ensemble-td3")
    by = {r.key.algorithm: r for r in rows}
    assert by["ensemble-td3"].key.shift == "{0,0,0}" and by["ensemble-td3"].verdict == "baseline"
    assert by["rrs"].key.shift == "{-0.5,0,+0.5}" and by["rrs"].verdict == "better"
    assert by["rrs"].paired.diff[0] == pytest.approx(10.0)
    rows0, _ = build_rows(ens + rrs)
    assert {r.key.algorithm: r.verdict for r in rows0} == {"ensemble-td3": "baseline", "rrs": "no baseline"}


def test_baseline_without_its_rows_is_one_line():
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
    assert _fmt_ci((1.0, float("nan"), float("nan")), 2) == "1.00"


def test_records_of_one_algorithm_with_different_settings_never_pool_into_one_row():
    """Two arms of one algorithm (the release's RND and the corrected optimizer) are two rows,
    each named by the setting that differs; a setting shared by every record names nothing."""
    import dataclasses

    def arm(optimizer, vals):
        return [dataclasses.replace(r, algorithm="rnd", run_key=r.run_key + optimizer,
                                    algo_config={"rnd_optimizer": optimizer, "rnd_out": 128, "shift": r.shift})
                for r in sweep(vals)]

    rows, _ = build_rows(arm("release", {0.0: [1, 2, 3], -1.0: [4, 5, 6]}) + arm("corrected", {0.0: [7, 8, 9]}))
    names = sorted({(r.key.algorithm, r.key.shift) for r in rows})
    assert names == [("rnd[rnd_optimizer=corrected]", "0"), ("rnd[rnd_optimizer=release]", "-1"),
                     ("rnd[rnd_optimizer=release]", "0")]
    by = {(r.key.algorithm, r.key.shift): r for r in rows}
    assert by[("rnd[rnd_optimizer=release]", "0")].seeds == (0, 1, 2)  # not six seeds from two arms
    rows, _ = build_rows(arm("release", {0.0: [1, 2, 3]}))
    assert {r.key.algorithm for r in rows} == {"rnd"}


def test_a_seed_recorded_twice_names_both_files(tmp_path, capsys):
    a, b = rec(0.0, 3, 10), rec(0.0, 3, 11)
    b = type(b).from_dict({**b.to_dict(), "run_key": "other"})
    folder = save_all(tmp_path / "res", [a, b])
    capsys.readouterr()
    code = main(["leaderboard", str(folder), "--out", str(tmp_path / "lb")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "RowKey(" not in err
    assert f"{a.run_key}.json" in err and "other.json" in err and "seed 3" in err


def test_an_unwritable_leaderboard_folder_is_one_line_and_leaves_the_old_files(tmp_path, capsys, monkeypatch):
    import errno

    from cli_helpers import assert_one_line_error, run_cli

    folder = save_all(tmp_path / "r", sweep({0.0: [1, 2], 8.0: [2, 3]}))
    out = tmp_path / "lb"
    out.mkdir()
    (out / "leaderboard.md").write_text("old")
    real_open = open

    def read_only(path, mode="r", *a, **kw):  # what a read-only filesystem answers (root ignores chmod)
        if "w" in mode and str(path).startswith(str(out)):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, mode, *a, **kw)

    monkeypatch.setattr("builtins.open", read_only)
    code, _, err = run_cli(["leaderboard", str(folder), "--out", str(out), "--no-plots"], capsys)
    monkeypatch.undo()
    assert_one_line_error(code, err, "leaderboard", "Read-only file system")
    assert (out / "leaderboard.md").read_text() == "old"


def _brute_pooled_p(diffs):
    """Independent oracle: enumerate every sign assignment of the pooled statistic itself."""
    import itertools

    flat = [(t, d) for t, ds in enumerate(diffs) for d in ds]
    def stat(signs):
        sums = [0.0] * len(diffs)
        for (t, d), s in zip(flat, signs):
            sums[t] += s * d / len(diffs[t])
        return abs(sum(sums) / len(diffs))
    obs = stat([1] * len(flat))
    hits = sum(stat(s) >= obs - 1e-12 for s in itertools.product((1, -1), repeat=len(flat)))
    return hits / 2 ** len(flat)


def test_pooled_paired_test_matches_brute_force_and_weighs_tasks_equally():
    from offshift import stats

    diffs = [np.array([1.0, -0.5, 2.0]), np.array([0.3, 0.1, -0.2, 0.4, 0.5]), np.array([-1.0, 3.0])]
    delta, n, p = stats.stratified_paired(diffs)
    assert n == 10 and delta == pytest.approx((2.5 / 3 + 1.1 / 5 + 1.0) / 3)
    assert p == pytest.approx(_brute_pooled_p(diffs))


def test_pooled_paired_test_keeps_its_error_rate_under_the_null():
    """Tasks of very different scales and skewed differences, symmetric under the null: the
    rejection rate at 5% stays at or below 5% (binomial slack for 2,000 trials); a real gain of
    one spread in every task is found most of the time (9 pairs: exact, 512 sign vectors)."""
    from offshift import stats

    rng = np.random.default_rng(0)
    trials, rejects, power = 2000, 0, 0
    for _ in range(trials):
        null = [rng.choice((-1, 1), 3) * rng.exponential(scale, 3) for scale in (1.0, 30.0, 300.0)]
        rejects += stats.stratified_paired(null)[2] <= 0.05
    for _ in range(200):
        power += stats.stratified_paired([rng.normal(1.0, 1.0, 3) for _ in range(3)])[2] <= 0.05
    assert rejects / trials <= 0.05 + 3 * np.sqrt(0.05 * 0.95 / trials)
    assert power / 200 > 0.5


def test_pooled_verdict_decides_what_no_cell_can():
    """Five seeds per task: no cell can reach p <= 0.05 (2/32), but 15 pairs over three tasks can;
    the pairing is by seed, so a large seed effect does not hide a small consistent gain."""
    seed_effect = [0.0, 40.0, -30.0, 15.0, 70.0]
    recs = []
    for task in ("offshift/a-v0", "offshift/b-v0", "offshift/c-v0"):
        recs += sweep({0.0: [30 + e for e in seed_effect], 8.0: [31 + e for e in seed_effect],
                       -8.0: [30 + e + (1 if i % 2 else -1) for i, e in enumerate(seed_effect)]}, task=task)
    rows, _ = build_rows(recs)
    assert {r.verdict for r in rows if r.key.shift == "+8"} == {"no difference shown"}
    aggs = {a.shift: a for a in build_aggregates(rows, reps=200)}
    assert aggs["+8"].verdict == "better" and aggs["+8"].pairs == 15 and aggs["+8"].diff == pytest.approx(1.0)
    assert aggs["+8"].p == pytest.approx(2 / 2 ** 15) and aggs["+8"].p_holm == pytest.approx(2 * 2 / 2 ** 15)
    assert aggs["-8"].verdict == "no difference shown" and aggs["0"].verdict == "baseline"
    one_task = {a.shift: a for a in build_aggregates([r for r in rows if r.key.task == "offshift/a-v0"], reps=200)}
    assert one_task["+8"].verdict.startswith("not judged")
    disjoint = [r for r in recs if (r.shift == 0.0 and r.seed < 2) or (r.shift != 0.0 and r.seed >= 2)]
    no_pairs = {a.shift: a for a in build_aggregates(build_rows(disjoint)[0], reps=200)}["+8"]
    assert no_pairs.verdict == "not judged: no pairs" and no_pairs.diff is None and no_pairs.p is None
    few = [r for r in recs if r.seed < 1]
    assert {a.shift: a for a in build_aggregates(build_rows(few)[0], reps=200)}["+8"].verdict == "not judged: n < 5"


def test_sign_flip_refuses_non_finite_differences():
    """A NaN compares false with every flipped sum, which would read as p = 0: refused instead."""
    from offshift import stats

    for bad in ([1.0, float("nan"), 2.0], [1.0, float("inf")]):
        with pytest.raises(ValueError, match="finite"):
            stats.sign_flip_pvalues(np.array(bad))


def test_a_tiny_p_value_is_never_written_as_zero() -> None:
    # A Monte-Carlo sign-flip p (more than 16 pairs) is at least 1/50,001 = 2e-5: rounded to 4
    # decimals it read "0.0" in aggregates.csv. Small ones keep 2 significant figures.
    from offshift.leaderboard import _p

    assert _p(1.99996e-05) == 2e-05
    assert _p(7.6e-07, 6) == 7.6e-07 and _p(2 / 2**16, 6) == 3.1e-05
    assert _p(0.004321) == 0.0043 and _p(0.0625, 6) == 0.0625 and _p(0.28764) == 0.2876
    assert _p(None) == "" and _p(math.nan) == ""
