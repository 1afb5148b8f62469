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
from offshift.records import EvalPoint, host_kind, load_records, machine_info
from offshift.sweep import sweep

ROOT = Path(__file__).resolve().parent.parent
PINNED = ROOT / "leaderboards" / "pinned-pendulum-tiny"
# One reference per kind of host: float32 kernels round differently on different processors
# (MKL and oneDNN choose their kernels by CPU) and under different SIMD dispatch levels
# (torch.backends.cpu.get_cpu_capability(); ATEN_CPU_CAPABILITY=default moved every seed on an
# AVX2 host), and training amplifies the difference: PINNED's seeds came out 1e-8 to 2.4 % apart
# on an AVX2 host and on an AMD family-26 AVX-512 host, whose two references agreed bit for bit.
# Each reference's records name their host in machine (offshift.records.host_kind). A host takes
# the reference of its full kind, else the one of its dispatch level.
#
# Since Adam steps with foreach ops (commit d469aa8; the fused kernel before made a member's
# numbers depend on its place), every trained number differs from what the code before made.
# The two current references were made on an AMD family-26 host, the AVX2 one under
# ATEN_CPU_CAPABILITY=avx2: with the code before the change, that stand-in reproduced the
# reference made on a real AVX2 host (vendor unrecorded) bit for bit. PINNED's own records were
# made on an AVX-512 host of another kind (vendor unrecorded, matmul peak 154-166 GFLOP/s) by the
# code before the change. They stay committed as what that code made, but no host of that kind
# has been at hand since, so such a host has no current reference and the exact check skips there.
REFERENCES = {
    "AuthenticAMD family 26 AVX512": ROOT / "leaderboards" / "pinned-pendulum-tiny-amd26-avx512",
    "AVX2": ROOT / "leaderboards" / "pinned-pendulum-tiny-avx2",
}
OUTDATED = {"AVX512": PINNED}  # made by the fused-Adam code; kept as its record, not compared against
CURRENT = REFERENCES["AuthenticAMD family 26 AVX512"]
REMADE_AT = "d469aa8001fb3050e0fb59fa52a4299842b9bc42"  # the commit whose code made every current reference


def reference_for(machine: dict) -> Path | None:
    return REFERENCES.get(host_kind(machine)) or REFERENCES.get(str(machine.get("cpu_capability")))


def test_each_kind_specific_reference_was_made_on_its_kind():
    for kind, ref in REFERENCES.items():
        records = load_records([ref / "results"])
        assert len(records) == 6
        made_on = {host_kind(r.machine) if " " in kind else r.machine.get("cpu_capability", "AVX512")
                   for r in records}
        assert made_on == {kind}, ref


def test_the_current_references_were_made_by_the_foreach_adam_code_and_the_outdated_one_before():
    def commits(ref: Path) -> set[str]:
        return {str(r.code.commit) if r.code else "none" for r in load_records([ref / "results"])}

    for ref in REFERENCES.values():
        assert commits(ref) == {REMADE_AT}, ref  # remade: update REMADE_AT
    assert all(REMADE_AT not in commits(ref) for ref in OUTDATED.values())


def test_a_host_takes_the_reference_of_its_full_kind_else_of_its_dispatch_level():
    amd = {"cpu_vendor": "AuthenticAMD", "cpu_family": "26", "cpu_capability": "AVX512"}
    assert reference_for(amd) == REFERENCES["AuthenticAMD family 26 AVX512"]
    assert reference_for({**amd, "cpu_family": "25"}) is None  # AVX-512 of another kind: OUTDATED only
    assert reference_for({**amd, "cpu_vendor": "GenuineIntel", "cpu_capability": "AVX2"}) == REFERENCES["AVX2"]
    assert reference_for({**amd, "cpu_capability": "DEFAULT"}) is None
    assert host_kind(amd) == "AuthenticAMD family 26 AVX512" and host_kind({}) == "unrecorded"


def test_pinned_sweep_reproduces_the_committed_leaderboard_exactly(tmp_path, capsys):
    machine = machine_info()
    ref = reference_for(machine)
    if ref is None:
        outdated = OUTDATED.get(str(machine.get("cpu_capability")))
        why = f"; {outdated.name} was made by the code before foreach Adam" if outdated else ""
        pytest.skip(f"no current pinned reference for a {host_kind(machine)} host (references: {sorted(REFERENCES)}"
                    f"{why}); make one by running {PINNED / 'spec.toml'} on such a host and add it to REFERENCES")
    out = sweep(PINNED / "spec.toml", tmp_path / "res", progress=False)
    assert out["completed"] == 3 and out["failed"] == 0
    capsys.readouterr()
    assert main(["check", str(tmp_path / "res"), "--against", str(ref), "--exact", "--two-sided"]) == 0
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("2 ok, 0 regressed, 0 improved, 0 differs, 0 missing, 0 new"), summary


def _policy_records(folder: Path, act) -> Path:
    """The committed pinned records with their final evaluation replaced by ``act``'s, on the
    same evaluation seeds (what a broken agent would have recorded)."""
    folder.mkdir()
    for i, rec in enumerate(load_records([CURRENT / "results"])):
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
    assert main(["check", str(folder), "--against", str(CURRENT), "--exact"]) == 1
    out = capsys.readouterr()
    assert "0 ok" in out.out and ("DIFFERS" in out.err or "REGRESSED" in out.err), (out.out, out.err, means)
    if policy == "zero":
        # zero torque scores about -1142, above the pinned reference: the interval check alone
        # calls it "improved", which is why the pinned check is exact
        assert np.mean(means) == pytest.approx(-1142, abs=5)
        assert main(["check", str(folder), "--against", str(CURRENT)]) == 0


@pytest.mark.parametrize("kind", ["AVX2", "DEFAULT"])
def test_an_exact_mismatch_names_the_kinds_of_host_when_they_differ(tmp_path, capsys, kind):
    """A seed that differs is reported with the two SIMD dispatch levels when they are not the same."""
    ref = REFERENCES["AVX2"]
    folder = tmp_path / "res"
    folder.mkdir()
    for i, rec in enumerate(load_records([ref / "results"])):
        d = 1e-3 if rec.seed == 0 else 0.0
        point = dataclasses.replace(rec.final, mean_return=rec.final.mean_return + d,
                                    returns=tuple(x + d for x in rec.final.returns))
        dataclasses.replace(rec, final=point, curve=(point,), best=point,
                            machine={**rec.machine, "cpu_capability": kind}).save(folder / f"{i}.json")
    capsys.readouterr()
    assert main(["check", str(folder), "--against", str(ref), "--exact"]) == 1
    err = capsys.readouterr().err
    assert "DIFFERS" in err and "seed 0:" in err
    machine = load_records([ref / "results"])[0].machine
    mine, theirs = host_kind({**machine, "cpu_capability": kind}), host_kind(machine)
    assert theirs.endswith("AVX2")
    named = f"host of the runs {mine}, of the reference {theirs}" in err
    assert named == (kind != "AVX2"), err
