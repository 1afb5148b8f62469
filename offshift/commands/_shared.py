"""Argument helpers and output the training subcommands share (train, online, quickstart).

Not a subcommand: ``offshift.cli`` registers only the names in its ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from offshift.errors import ConfigError

if TYPE_CHECKING:
    from offshift.records import RunRecord

# Set on the parsed namespace by the CLI itself, not options a user gave.
_NOT_OPTIONS = ("func", "command", "command_line", "_shifts_flag", "_shifts_problem")


def accept_negative_lists(parser: argparse.ArgumentParser) -> None:
    """Let ``--shifts -8,0,8`` parse: argparse takes a value that starts with '-' for an option
    unless it looks like a negative number, and its test for that (a private attribute, present
    in every CPython 3.x argparse) knows no comma lists. Without the attribute, ``--shifts=-8,0``
    still works."""
    if hasattr(parser, "_negative_number_matcher"):
        parser._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.eE+-]*(,[-+]?[\d.eE+-]*)+$")


class _ShiftsFlag(argparse.Action):
    """``--shifts LIST``, or a hidden older spelling of it that takes one shift (``--shift B``,
    ``--reward-shift B``); the value lands in ``args.shifts`` either way. A second shift flag or
    a list given to a one-shift spelling is noted and refused by :func:`shifts_arg` (a
    :class:`ConfigError`, one line), never silently replacing the first."""

    def __init__(self, *args: Any, single: bool = False, **kwargs: Any) -> None:
        self.single = single
        super().__init__(*args, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        first = getattr(namespace, "_shifts_flag", None)
        if first is not None:
            namespace._shifts_problem = f"give the shifts once, as --shifts LIST (got {first} and {option_string})"
        elif self.single and "," in str(values):
            namespace._shifts_problem = f"{option_string} takes one shift; give several as --shifts LIST"
        namespace._shifts_flag = option_string
        setattr(namespace, self.dest, values)


def add_shifts_flag(parser: argparse.ArgumentParser, help: str, *, aliases: tuple[str, ...] = ("--shift",)) -> None:
    """``--shifts LIST``: the reward shifts b, one member per shift, in every training command.

    ``aliases`` (``--shift``, ``--reward-shift``) are the flag's older spellings: hidden from
    ``--help``, each takes one shift and means ``--shifts B``.
    """
    parser.add_argument("--shifts", dest="shifts", default=None, metavar="LIST", action=_ShiftsFlag, help=help)
    for alias in aliases:
        parser.add_argument(alias, dest="shifts", default=None, action=_ShiftsFlag, single=True, help=argparse.SUPPRESS)


def shifts_arg(args: argparse.Namespace) -> tuple[float, ...] | None:
    """The parsed ``--shifts`` (None when not given); :class:`ConfigError` for a flag given twice."""
    problem = getattr(args, "_shifts_problem", None)
    if problem is not None:
        raise ConfigError(problem)
    return None if args.shifts is None else parse_shifts(args.shifts)


def parse_shifts(text: str) -> tuple[float, ...]:
    """``"0,1,8,-8"`` -> ``(0.0, 1.0, 8.0, -8.0)``; :class:`ConfigError` naming the bad item."""
    items = [s.strip() for s in text.split(",")]
    out: list[float] = []
    for s in items:
        try:
            v = float(s)
        except ValueError:
            raise ConfigError(
                f"--shifts: '{s}' is not a number (expected a comma-separated list like 0,1,8,-8)"
            ) from None
        if not math.isfinite(v):
            raise ConfigError(f"--shifts: '{s}' is not a finite number")
        if v in out:  # -0 == 0: one shift, one run key
            same = items[out.index(v)]
            twice = f"'{s}' appears twice" if same == s else f"'{same}' and '{s}' are the same shift"
            raise ConfigError(f"--shifts: {twice}; each shift trains once")
        out.append(v)
    return tuple(out)


def parse_seeds(name: str, text: str) -> tuple[int, ...]:
    """``"0,1,2"`` or ``"0-4"`` (or both, ``"0-2,7"``) -> sorted unique seeds >= 0; a
    :class:`ConfigError` naming the flag and the bad item."""
    out: set[int] = set()
    for item in (s.strip() for s in text.split(",")):
        lo, dash, hi = item.partition("-")
        try:
            a, b = int(lo), int(hi if dash else lo)
        except ValueError:
            raise ConfigError(f"{name}: '{item}' is not a seed (expected integers >= 0 like 0,1,2 or 0-4)") from None
        if b < a:
            raise ConfigError(f"{name}: '{item}' is an empty range")
        out.update(range(a, b + 1))
    return tuple(sorted(out))


def algo_overrides(args: argparse.Namespace, flags: dict[str, str]) -> dict[str, Any]:
    """``--set FIELD=VALUE`` merged with the dedicated flags that set an algorithm Config field
    (``flags``: field -> flag, e.g. ``{"batch_size": "--batch-size"}``); a flag and ``--set``
    that disagree are refused."""
    out = parse_key_values(args.set, "--set")
    for name, flag in flags.items():
        value = getattr(args, name)
        if value is None:
            continue
        if name in out and out[name] != value:
            raise ConfigError(f"{flag} {_flag_value(value)} disagrees with --set {name}={_flag_value(out[name])}")
        out[name] = value
    return out


def _flag_value(value: Any) -> str:
    return ",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else str(value)


def parse_key_values(items: list[str], flag: str, what: str = "FIELD") -> dict[str, Any]:
    """``["critic_hidden=[64,64]", "tau=0.01"]`` -> values parsed as JSON (lists become tuples), else strings."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"{flag} {item!r}: expected {what}=VALUE")
        key, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        out[key.strip()] = tuple(value) if isinstance(value, list) else value
    return out


def canonical_command(args: argparse.Namespace, command: str) -> str:
    """``offshift COMMAND`` with every option as parsed spelled out, for the run record (re-runnable)."""
    parts = ["offshift", command]
    for key, value in sorted(vars(args).items()):
        if key in _NOT_OPTIONS or value is None or value is False or value == []:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            parts.append(flag)
        elif isinstance(value, list):
            parts += [f"{flag}={v}" for v in value]
        else:
            parts.append(f"{flag}={value}")
    return shlex.join(parts)


def add_threads_flag(parser: argparse.ArgumentParser) -> None:
    """``--threads N``: torch's intra-op CPU threads, in every training command (checked by :func:`check_threads`)."""
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's, one per core); 1 is about as fast for the small "
        "preset and much faster on a machine that is busy with other work",
    )


def check_threads(threads: int | None) -> None:
    """``--threads`` below 1 is a usage error, found before anything is loaded."""
    if threads is not None and threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}")


def set_threads(threads: int | None) -> None:
    """Set torch's intra-op CPU threads for this process (the CLI's choice, never on import)."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def format_table(records: list[Any]) -> str:
    """A small fixed-width table: dataset, algo, shift, seed, normalized score, raw return, status."""
    rows = list(iter_records(records))
    head = ("dataset", "algo", "shift", "mode", "seed", "score", "return", "status")
    lines = [
        (
            str(r["dataset"]),
            r["algorithm"],
            "-" if r["shift"] is None else f"{r['shift']:+g}",
            r["terminal_mode"],
            str(r["seed"]),
            "n/a" if r["normalized_score"] is None else f"{r['normalized_score']:.1f}",
            "n/a" if r["return"] is None else f"{r['return']:.1f}",
            r["status"],
        )
        for r in rows
    ]
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(head)]
    fmt = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([fmt(head), fmt(tuple("-" * w for w in widths)), *map(fmt, lines)])


def iter_records(records: Iterable[RunRecord]) -> Iterable[dict[str, Any]]:
    """Rows for a table: dataset, algorithm, shift, seed, normalized score, raw return, status."""
    for r in records:
        yield {
            "dataset": (r.dataset.dataset_id or r.dataset.source) if r.dataset else r.env_id,
            "algorithm": r.algorithm,
            "shift": r.shift,
            "terminal_mode": r.terminal_mode,
            "seed": r.seed,
            "normalized_score": r.final_score,
            "return": r.final_return,
            "status": r.status,
        }
