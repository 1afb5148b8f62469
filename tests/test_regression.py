"""The project's own regression check: re-run the pinned tiny sweep and `offshift check` it
against the committed leaderboard (what a user puts in their CI)."""

from __future__ import annotations

from pathlib import Path

from offshift.cli import main
from offshift.sweep import sweep

ROOT = Path(__file__).resolve().parent.parent
PINNED = ROOT / "leaderboards" / "pinned-pendulum-tiny"


def test_pinned_sweep_passes_check_against_committed_leaderboard(tmp_path, capsys):
    out = sweep(PINNED / "spec.toml", tmp_path / "res", progress=False)
    assert out["completed"] == 3 and out["failed"] == 0
    capsys.readouterr()
    assert main(["check", str(tmp_path / "res"), "--against", str(PINNED), "--require-all"]) == 0
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("2 ok, 0 regressed")
