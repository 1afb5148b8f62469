"""The ``offshift`` command line: a thin shell over the library.

Each subcommand lives in ``offshift/commands/<name>.py`` with ``register(subparsers)``
that adds its parser and sets ``func``. Expected errors (:class:`OffshiftError`) become
one line on stderr and exit status 2; usage errors are argparse's (also status 2).
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys
from collections.abc import Sequence

from offshift import __version__
from offshift.errors import OffshiftError

# Order is the order shown in --help.
COMMANDS = ("relabel", "datasets", "train", "online", "sweep", "leaderboard", "check", "quickstart")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offshift",
        description="What a reward shift r' = k*r + b does to value-based agents: "
        "relabel datasets, train offline/online agents, sweep shifts, build leaderboards.",
    )
    parser.add_argument("--version", action="version", version=f"offshift {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f"offshift.commands.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    # The exact command, recorded in run records and leaderboard headers.
    args.command_line = shlex.join(["offshift", *argv])
    try:
        result = args.func(args)
    except OffshiftError as exc:
        print(f"offshift {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"offshift {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `offshift ... | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:  # a full, read-only or forbidden folder: one line, not a traceback
        from offshift.atomic import UNWRITABLE

        if exc.errno not in UNWRITABLE:
            raise
        print(f"offshift {args.command}: error: {exc.filename or 'a file'}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except RecursionError:  # pragma: no cover - a hostile input nested beyond what the parsers recurse
        print(f"offshift {args.command}: error: input nested too deeply to read", file=sys.stderr)
        return 2
    except MemoryError:  # pragma: no cover - an allocation the estimates did not foresee
        print(f"offshift {args.command}: error: out of memory (lower --batch-size or use a smaller dataset)",
              file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
