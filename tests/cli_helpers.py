"""Helpers for CLI tests: run ``offshift`` in-process and check the one-line error contract."""

from __future__ import annotations

from collections.abc import Sequence

from offshift.cli import main


def run_cli(argv: Sequence[str], capsys) -> tuple[int, str, str]:
    """``offshift *argv`` in this process: (exit code, stdout, stderr)."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, command: str, match: str | None = None) -> None:
    """An expected error: exit 2 and exactly one line ``offshift COMMAND: error: ...`` (containing ``match``)."""
    assert code == 2, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"offshift {command}: error:"), lines[0]
    if match is not None:
        assert match in lines[0], lines[0]
