"""The project's own regression check: re-run the pinned tiny sweep and `offshift check` it
against the committed leaderboard (what a user puts in their CI).

The pinned run is deterministic on CPU, so the check is exact (every seed's score equals the
committed one) on top of the interval check; a policy that is not the pinned one must fail it
even where its mean lands inside -- or above -- the reference interval."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from offshift.cli import main
from offshift.evaluate import evaluate
from offshift.records import EvalPoint, load_records
from offshift.sweep import sweep

ROOT = Path(__file__).resolve().parent.parent
PINNED = ROOT / "leaderboards" / "pinned-pendulum-tiny"


def test_pinned_sweep_reproduces_the_committed_leaderboard_exactly(tmp_path, capsys):
    out = sweep(PINNED / "spec.toml", tmp_path / "res", progress=False)
    assert out["completed"] == 3 and out["failed"] == 0
    capsys.readouterr()
    assert main(["check", str(tmp_path / "res"), "--against", str(PINNED), "--exact", "--two-sided"]) == 0
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("2 ok, 0 regressed, 0 improved, 0 differs, 0 missing, 0 new"), summary


def _policy_records(folder: Path, act) -> Path:
    """The committed pinned records with their final evaluation replaced by ``act``'s, on the
    same evaluation seeds (what a broken agent would have recorded)."""
    folder.mkdir()
    for i, rec in enumerate(load_records([PINNED / "results"])):
        res = evaluate(act, rec.eval_env or rec.env_id, episodes=len(rec.eval_seeds), seed=rec.seed)
        assert res.seeds == rec.eval_seeds  # the same start states as the pinned run
        point = EvalPoint(step=rec.final.step, mean_return=res.mean_returns[0], std_return=res.std_returns[0],
                          normalized_score=None, returns=res.returns[0], lengths=res.lengths[0])
        dataclasses.replace(rec, final=point, curve=(point,), best=point).save(folder / f"{i}.json")
    return folder


@pytest.mark.parametrize("policy", ["zero", "random"])
def test_a_policy_that_is_not_the_pinned_one_fails(tmp_path, capsys, policy):
    gen = torch.Generator().manual_seed(0)
    act = {"zero": lambda obs: torch.zeros(*obs.shape[:-1], 1),
           "random": lambda obs: 4.0 * torch.rand(*obs.shape[:-1], 1, generator=gen) - 2.0}[policy]
    folder = _policy_records(tmp_path / policy, act)
    means = [r.final.mean_return for r in load_records([folder])]
    capsys.readouterr()
    assert main(["check", str(folder), "--against", str(PINNED), "--exact"]) == 1
    out = capsys.readouterr()
    assert "0 ok" in out.out and ("DIFFERS" in out.err or "REGRESSED" in out.err), (out.out, out.err, means)
    if policy == "zero":
        # zero torque scores about -1142, above the pinned reference: the interval check alone
        # calls it "improved", which is why the pinned check is exact
        assert np.mean(means) == pytest.approx(-1142, abs=5)
        assert main(["check", str(folder), "--against", str(PINNED)]) == 0
