"""The double-shift guard: data whose provenance records a relabel is not shifted again by accident.

``offshift relabel`` writes the relabel into the dataset's provenance. Shifting such data
again (a second relabel, ``train --shifts`` with a b != 0, a sweep) is refused with one
line naming the earlier shift unless ``--allow-reshift``; training on it with b = 0 is
fine. Records carry the total transform the agent trained on (provenance chain + own).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import offshift.data as od
from offshift.errors import ConfigError
from offshift.records import RunRecord, load_records

from cli_helpers import assert_one_line_error, run_cli

TINY_BCQ = ["--set", "actor_hidden=[8,8]", "--set", "critic_hidden=[8,8]", "--set", "vae_hidden=[8,8]",
            "--set", "num_eval_actions=2", "--set", "num_sampled_actions=2"]


@pytest.fixture
def shifted(tmp_path, capsys) -> Path:
    """A Pendulum file relabeled once by ``offshift relabel --shift 8``."""
    from test_train import pendulum_data

    src = tmp_path / "hopper.hdf5"
    od.save(pendulum_data(episodes=2, length=10), str(src))
    out = tmp_path / "hopper-b8.hdf5"
    code, _, err = run_cli(["relabel", str(src), "--shift", "8", "--out", str(out)], capsys)
    assert code == 0, err
    return out


def _train_args(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--algo", "bcq", "--dataset", str(data), "--preset", "small", *TINY_BCQ, "--steps", "2",
            "--batch-size", "4", "--eval-every", "0", "--eval-episodes", "1", "--max-episode-steps", "2",
            "--out", str(out), "--no-progress", *extra]


def test_second_relabel_refused_naming_the_first(shifted, tmp_path, capsys):
    again = tmp_path / "hopper-b16.hdf5"
    code, _, err = run_cli(["relabel", str(shifted), "--shift", "8", "--out", str(again)], capsys)
    assert_one_line_error(code, err, "relabel", "hopper-b8.hdf5: provenance already records a relabel "
                                                "(k=1, b=+8, plain); "
                                                "pass --allow-reshift to shift again")
    assert not again.exists()
    code, _, err = run_cli(["relabel", str(shifted), "--shift", "8", "--out", str(again), "--allow-reshift"], capsys)
    assert code == 0, err
    steps = od.load(str(again)).meta.provenance
    assert [(s["op"], s["shift"]) for s in steps] == [("relabel", 8.0), ("relabel", 8.0)]


def test_train_with_a_shift_on_relabeled_data_refused(shifted, tmp_path, capsys):
    code, _, err = run_cli(_train_args(shifted, tmp_path / "out", "--shifts=0,8"), capsys)
    assert_one_line_error(code, err, "train", "provenance already records a relabel (k=1, b=+8, plain)")
    assert "--allow-reshift" in err
    assert not (tmp_path / "out").exists()
    code, _, err = run_cli(_train_args(shifted, tmp_path / "out2", "--scale", "2"), capsys)  # a scale shifts too
    assert_one_line_error(code, err, "train", "provenance already records a relabel")


def test_train_with_b0_on_relabeled_data_records_the_total(shifted, tmp_path, capsys):
    code, _, err = run_cli(_train_args(shifted, tmp_path / "out"), capsys)
    assert code == 0, err
    (rec,) = load_records([tmp_path / "out" / "records"])
    assert rec.shift == 0.0
    assert rec.reward_transform == {"scale": 1.0, "shift": 8.0, "relabels": 1}


def test_allow_reshift_trains_and_records_the_composed_shift(shifted, tmp_path, capsys):
    code, _, err = run_cli(_train_args(shifted, tmp_path / "out", "--shifts=0,8", "--scale", "0.5", "--allow-reshift"),
                           capsys)
    assert code == 0, err
    recs = load_records([tmp_path / "out" / "records"])
    # r_data = r + 8; the run trains on 0.5 * r_data + b = 0.5 r + 4 + b
    assert [r.reward_transform for r in recs] == [{"scale": 0.5, "shift": 4.0, "relabels": 2},
                                                  {"scale": 0.5, "shift": 12.0, "relabels": 2}]


def test_fresh_data_records_its_own_shift(tmp_path, capsys):
    from test_train import pendulum_data

    src = tmp_path / "p.hdf5"
    od.save(pendulum_data(episodes=2, length=10), str(src))
    code, _, err = run_cli(_train_args(src, tmp_path / "out", "--shift", "3"), capsys)
    assert code == 0, err
    (rec,) = load_records([tmp_path / "out" / "records"])
    assert rec.reward_transform == {"scale": 1.0, "shift": 3.0, "relabels": 1}


def test_old_records_without_the_field_still_load(tmp_path):
    rec = RunRecord(run_key="k", group_key="g", algorithm="bcq", kind="offline", env_id="Pendulum-v1")
    d = rec.to_dict()
    del d["reward_transform"]
    assert RunRecord.from_dict(d).reward_transform is None


def _spec(path: Path, data: Path, *, shifts, allow: bool | None = None) -> Path:
    allow_line = "" if allow is None else f"allow_reshift = {str(allow).lower()}\n"
    path.write_text(
        f'name = "re"\nkind = "offline"\ndatasets = ["{data}"]\nalgorithms = ["bcq"]\nshifts = {list(shifts)}\n'
        f'seeds = [0]\npreset = "small"\n{allow_line}[budget]\nsteps = 2\neval_every = 0\neval_episodes = 1\n'
        "[overrides.bcq]\nactor_hidden = [8, 8]\ncritic_hidden = [8, 8]\nvae_hidden = [8, 8]\nbatch_size = 4\n"
        "num_eval_actions = 2\nnum_sampled_actions = 2\n"
    )
    return path


def test_sweep_refuses_before_the_first_job(shifted, tmp_path):
    from offshift.sweep import sweep

    spec = _spec(tmp_path / "s.toml", shifted, shifts=[0.0, 8.0])
    with pytest.raises(ConfigError,
                       match=r"hopper-b8.hdf5: provenance already records a relabel \(k=1, b=\+8, plain\); "
                                          r"set allow_reshift = true in the spec to shift again"):
        sweep(spec, tmp_path / "res", progress=False)
    assert not (tmp_path / "res" / "runs").exists()
    # b = 0 only: fine
    assert sweep(_spec(tmp_path / "s0.toml", shifted, shifts=[0.0]), tmp_path / "res0",
                 progress=False)["completed"] == 1


def test_sweep_allow_reshift_keeps_run_keys(shifted, tmp_path):
    """allow_reshift is a permission, not a number of the run: it leaves run keys (and done runs) alone."""
    from offshift.sweep import expand, load_spec, run_key, sweep

    a = expand(load_spec(_spec(tmp_path / "a.toml", shifted, shifts=[0.0, 8.0], allow=True)))
    b = expand(load_spec(_spec(tmp_path / "b.toml", shifted, shifts=[0.0, 8.0])))
    assert [run_key(r) for r in a] == [run_key(r) for r in b]
    out = sweep(tmp_path / "a.toml", tmp_path / "res", progress=False)
    assert out["completed"] == 1
    recs = load_records([tmp_path / "res" / "runs"])
    assert sorted(r.reward_transform["shift"] for r in recs) == [8.0, 16.0]


def test_library_relabel_composes_in_provenance(shifted):
    from offshift.relabel import relabel

    data = od.load(str(shifted))
    twice = relabel(data, shift=-8.0, scale=2.0)
    assert twice.meta.reward_transform == (2.0, 8.0)  # 2 (r + 8) - 8
    assert np.allclose(twice.rewards, 2 * data.rewards - 8, atol=1e-5)
