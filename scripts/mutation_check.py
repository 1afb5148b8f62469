"""Plant known bugs one at a time and report which ones the tests catch.

Usage::

    python scripts/mutation_check.py            # every mutant in scripts/mutants/*.toml
    python scripts/mutation_check.py --list     # names and descriptions only
    python scripts/mutation_check.py --only td3-online-critic-in-target --only bcq-mean-over-candidates
    python scripts/mutation_check.py --group td3 --group eval   # the mutants of td3.toml and eval.toml

Mutant files: ``scripts/mutants/<group>.toml``, one ``[[mutant]]`` table per planted bug::

    [[mutant]]
    name = "td3-max-of-twins"                  # unique across all files; used by --only
    file = "offshift/algos/td3.py"             # relative to the repository root
    old = "q_next = torch.min(q_next[:K], q_next[K:])"   # exact text, must occur exactly once
    new = "q_next = torch.max(q_next[:K], q_next[K:])"   # what replaces it
    description = "max instead of min of the twin critics in the TD target"
    tests = ["tests/test_reference_td3.py"]   # test files (or node ids) run against the mutant

How it works: the tracked files and the untracked ones git does not ignore (``git ls-files
--cached --others --exclude-standard``, as they are in the working tree now) are copied
once into a temporary folder; the working tree is never modified. The listed tests
are first run there unmutated (a baseline that fails makes every verdict meaningless, so
the script stops with exit 2). Then each mutant is applied to the copy alone, its tests run
with ``python -m pytest -q -x -p no:cacheprovider <tests>`` (the project's ``.venv`` python
when there is one, ``OMP_NUM_THREADS=1``, no bytecode written), and the file is restored.

Verdicts, one line per mutant:

* ``CAUGHT``  -- a listed test failed (or the run timed out, marked as such);
* ``MISSED``  -- every listed test passed with the bug in place;
* ``INVALID`` -- ``old`` does not occur exactly once in ``file`` (the mutant is stale).

Then ``N caught, M missed`` (and the invalid count). Exit status: 0 when every mutant is
caught, 1 when any is missed or invalid, 2 on a usage error or a failing baseline.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MUTANTS_DIR = ROOT / "scripts" / "mutants"
FIELDS = ("name", "file", "old", "new", "description", "tests")


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str
    old: str
    new: str
    description: str
    tests: tuple[str, ...]
    source: str  # the .toml it came from


def load_mutants(folder: Path = MUTANTS_DIR) -> list[Mutant]:
    out: list[Mutant] = []
    for path in sorted(folder.glob("*.toml")):
        with path.open("rb") as f:
            data = tomllib.load(f)
        for i, entry in enumerate(data.get("mutant", [])):
            missing = [k for k in FIELDS if k not in entry]
            if missing:
                raise SystemExit(f"{path.name}: mutant #{i + 1} lacks {', '.join(missing)}")
            tests = entry["tests"]
            if isinstance(tests, str) or not tests:
                raise SystemExit(f"{path.name}: mutant '{entry['name']}': tests must be a non-empty list of paths")
            if entry["old"] == entry["new"]:
                raise SystemExit(f"{path.name}: mutant '{entry['name']}': new is the same as old")
            out.append(Mutant(str(entry["name"]), str(entry["file"]), str(entry["old"]), str(entry["new"]),
                              " ".join(str(entry["description"]).split()), tuple(str(t) for t in tests), path.name))
    seen: dict[str, str] = {}
    for m in out:
        if m.name in seen:
            raise SystemExit(f"mutant name '{m.name}' is used in {seen[m.name]} and {m.source}")
        seen[m.name] = m.source
    return out


def python_executable() -> str:
    venv = ROOT / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def copy_tracked(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           check=True, capture_output=True).stdout.split(b"\0")
    for raw in files:
        if not raw:
            continue
        rel = raw.decode()
        src = ROOT / rel
        if not src.is_file():  # deleted in the working tree, or a submodule
            continue
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target)


def environment(copy: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1", PYTHONPATH=str(copy))
    return env


def run_tests(copy: Path, tests: tuple[str, ...], timeout: float) -> tuple[str, str]:
    """``("pass" | "fail" | "timeout", why)``: the first failure's test id and error line."""
    cmd = [python_executable(), "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
    try:
        proc = subprocess.run(cmd, cwd=copy, env=environment(copy), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", ""
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    failed = [ln for ln in lines if ln.startswith(("FAILED", "ERROR"))]
    errors = [ln for ln in lines if ln.startswith("E ")]
    why = " | ".join([*failed[:1], *(e.strip()[:200] for e in errors[:1])]) or "\n".join(lines[-5:])
    return ("pass" if proc.returncode == 0 else "fail"), why


def check_imports_copy(copy: Path) -> None:
    """The tests must import the copy's offshift, not the installed (editable) one."""
    probe = subprocess.run([python_executable(), "-c", "import offshift, sys; sys.stdout.write(offshift.__file__)"],
                           cwd=copy, env=environment(copy), capture_output=True, text=True)
    where = Path(probe.stdout.strip() or "?").resolve()
    if copy.resolve() not in where.parents:
        raise SystemExit(f"the temporary copy imports offshift from {where}, not from the copy; cannot test mutants")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", action="append", default=[], metavar="NAME", help="run only this mutant (repeatable)")
    ap.add_argument("--group", action="append", default=[], metavar="FILE",
                    help="run only the mutants of scripts/mutants/FILE.toml (repeatable)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("-v", "--verbose", action="store_true", help="also print which test failed, and how, per mutant")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per test run (default 600)")
    args = ap.parse_args(argv)

    mutants = load_mutants()
    if args.group:
        groups = {f"{g.removesuffix('.toml')}.toml" for g in args.group}
        unknown = sorted(groups - {m.source for m in mutants})
        if unknown:
            print(f"no mutants in scripts/mutants/{', '.join(unknown)}", file=sys.stderr)
            return 2
        mutants = [m for m in mutants if m.source in groups]
    if args.only:
        unknown = sorted(set(args.only) - {m.name for m in mutants})
        if unknown:
            print(f"unknown mutant(s): {', '.join(unknown)} (see --list)", file=sys.stderr)
            return 2
        mutants = [m for m in mutants if m.name in args.only]
    if args.list:
        for m in mutants:
            print(f"{m.name:40s} {m.source:10s} {m.description}")
        return 0
    if not mutants:
        print(f"no mutants in {MUTANTS_DIR}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="offshift-mutants-") as tmp:
        copy = Path(tmp) / "repo"
        copy.mkdir()
        copy_tracked(copy)
        check_imports_copy(copy)

        all_tests = tuple(dict.fromkeys(t for m in mutants for t in m.tests))
        verdict, tail = run_tests(copy, all_tests, args.timeout)
        if verdict != "pass":
            print(f"baseline: the unmutated tests do not pass ({verdict}); fix them first:\n{tail}", file=sys.stderr)
            return 2
        print(f"baseline: {len(all_tests)} test file(s) pass unmutated", flush=True)

        counts = {"CAUGHT": 0, "MISSED": 0, "INVALID": 0}
        width = max(len(m.name) for m in mutants)
        for m in mutants:
            path = copy / m.file
            original = path.read_text() if path.is_file() else None
            n = original.count(m.old) if original is not None else -1
            if n != 1:
                why = "file not found" if n < 0 else f"old text found {n} times"
                counts["INVALID"] += 1
                print(f"INVALID  {m.name:{width}s}  ({why}) {m.description}", flush=True)
                continue
            assert original is not None
            path.write_text(original.replace(m.old, m.new))
            try:
                t = time.perf_counter()
                verdict, why = run_tests(copy, m.tests, args.timeout)
                took = time.perf_counter() - t
            finally:
                path.write_text(original)
            status = "MISSED" if verdict == "pass" else "CAUGHT"
            counts[status] += 1
            extra = " (timeout)" if verdict == "timeout" else ""
            print(f"{status:7s}  {m.name:{width}s}  {m.description}{extra}  [{took:.0f}s]", flush=True)
            if args.verbose and verdict == "fail":
                print(f"         {'':{width}s}  -> {why}", flush=True)

    summary = f"{counts['CAUGHT']} caught, {counts['MISSED']} missed"
    if counts["INVALID"]:
        summary += f", {counts['INVALID']} invalid"
    print(f"{summary} ({time.perf_counter() - t0:.0f}s)")
    return 1 if counts["MISSED"] or counts["INVALID"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
