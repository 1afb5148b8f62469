"""Sweeps: a TOML spec expands to runs keyed by a hash of their config; finished keys are skipped.

A spec (see ``leaderboards/*/spec.toml``)::

    name = "offline-cpu"
    kind = "offline"                 # or "online"
    datasets = ["offshift/hopper-medium-10k-v0"]     # offline: dataset names/ids/paths
    algorithms = ["bcq", "cql"]
    shifts = [-8, 0, 1, 8, 20, 50]   # offline: batched into one process per group
    terminal_modes = ["plain", "absorbing"]
    scales = [1.0]
    seeds = [0, 1, 2]
    preset = "small"
    [budget]                          # steps, eval_every, eval_episodes, checkpoint_every
    steps = 5000
    [overrides.bcq]                   # Config fields per algorithm
    batch_size = 100

    # online specs name envs and arms instead of datasets/algorithms/shifts:
    envs = ["MountainCar-v0"]
    [[arms]]
    label = "DQN -0.5"
    algo = "dqn"
    overrides = { shift = -0.5 }

**Keys.** Every single run (one dataset/env, algorithm, shift, terminal mode, scale, seed,
budget, preset, overrides) has a *run key*: 16 hex digits of sha256 over its canonical
JSON. Offline runs that differ only in shift are grouped into one batched process (the
member axis): only the group's *missing* shifts are trained, so adding a shift or a seed
to a spec does only the new work, and member m of a batch reproduces the single run.

**Done.** A job writes one index file ``index/<run_key>.idx`` per run when it finishes
(completed or failed, with the error), atomically; a key whose index says ``completed`` is
skipped. Jobs take an exclusive lock file (``O_CREAT|O_EXCL``) in their folder, so two
sweeps sharing a results folder never run the same job twice; a lock whose process is
gone (same host) is stale and taken over. An interrupted job resumes from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offshift.atomic import write_json_atomic, write_text_atomic
from offshift.errors import ConfigError, OffshiftError
from offshift.records import config_hash

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

KINDS = ("offline", "online")
BUDGET_FIELDS = ("steps", "eval_every", "eval_episodes", "checkpoint_every")


# -- the spec ---------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Arm:
    """One online variant: an algorithm with fixed overrides, shown under ``label``."""

    label: str
    algo: str
    overrides: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from offshift.algos.registry import names

        if not isinstance(self.label, str) or not self.label:
            raise ConfigError(f"arms: label must be a non-empty string, got {self.label!r}")
        online = names("online")
        if self.algo not in online:
            raise ConfigError(f"arms: algo must be one of {', '.join(online)}, got {self.algo!r}")
        if not isinstance(self.overrides, Mapping):
            raise ConfigError(f"arms: overrides of '{self.label}' must be a table, got {self.overrides!r}")


@dataclass(frozen=True, kw_only=True)
class SweepSpec:
    name: str
    kind: str
    seeds: tuple[int, ...]
    budget: Mapping[str, int]
    preset: str = "small"
    datasets: tuple[str, ...] = ()
    algorithms: tuple[str, ...] = ()
    shifts: tuple[float, ...] = (0.0,)
    terminal_modes: tuple[str, ...] = ("plain",)
    scales: tuple[float, ...] = (1.0,)
    gamma: float | None = None
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    envs: tuple[str, ...] = ()
    arms: tuple[Arm, ...] = ()
    device: str = "cpu"
    allow_reshift: bool = False
    """Shift datasets whose provenance already records a relabel (a permission: not part of run keys)."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"kind must be one of {', '.join(KINDS)}, got '{self.kind}'")
        if not self.seeds:
            raise ConfigError("seeds must name at least one seed")
        if "steps" not in self.budget:
            raise ConfigError("budget.steps is required")
        unknown = set(self.budget) - set(BUDGET_FIELDS)
        if unknown:
            raise ConfigError(f"budget has unknown field(s) {sorted(unknown)}; allowed: {', '.join(BUDGET_FIELDS)}")
        if self.kind == "offline" and (not self.datasets or not self.algorithms):
            raise ConfigError("an offline spec needs datasets and algorithms")
        if self.kind == "online" and (not self.envs or not self.arms):
            raise ConfigError("an online spec needs envs and arms")
        self._check_values()

    def _check_values(self) -> None:
        """Every value of the right type and range, so that a bad spec fails here, not in each job."""
        from offshift.algos.registry import names
        from offshift.relabel import TERMINAL_MODES

        offline = names("offline")

        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        def count(v: Any, minimum: int) -> bool:
            return isinstance(v, int) and not isinstance(v, bool) and v >= minimum

        lists: tuple[tuple[str, Callable[[Any], bool], str], ...] = (
            ("seeds", lambda v: count(v, 0), "integers >= 0"),
            ("datasets", lambda v: isinstance(v, str) and bool(v), "names"),
            ("envs", lambda v: isinstance(v, str) and bool(v), "env ids"),
            ("algorithms", lambda v: v in offline, f"offline algorithms ({', '.join(offline)})"),
            ("shifts", number, "finite numbers"),
            ("scales", lambda v: number(v) and v > 0, "finite numbers > 0"),
            ("terminal_modes", lambda v: v in TERMINAL_MODES, f"terminal modes ({', '.join(TERMINAL_MODES)})"),
        )
        for name, ok, what in lists:
            values = getattr(self, name)
            if not isinstance(values, tuple) or not all(ok(v) for v in values):
                raise ConfigError(f"{name} must be a list of {what}, got {_shown(values)}")
        for name in ("name", "preset", "device"):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"{name} must be a string, got {getattr(self, name)!r}")
        if not isinstance(self.allow_reshift, bool):
            raise ConfigError(f"allow_reshift must be true or false, got {self.allow_reshift!r}")
        for name in ("seeds", "datasets", "envs", "algorithms", "shifts", "scales", "terminal_modes"):
            _check_unique(name, getattr(self, name))
        labels = [a.label for a in self.arms]
        _check_unique("arms: label", labels)
        if self.gamma is not None and not (number(self.gamma) and 0.0 < self.gamma < 1.0):
            raise ConfigError(f"gamma must be a number in (0, 1), got {self.gamma!r}")
        for name, value in self.budget.items():
            if not count(value, 1 if name in ("steps", "eval_episodes") else 0):
                raise ConfigError(f"budget.{name} must be an integer >= "
                                  f"{1 if name in ('steps', 'eval_episodes') else 0}, "
                                  f"got {value!r}")
        if not all(isinstance(v, Mapping) for v in self.overrides.values()):
            raise ConfigError("overrides must hold one table per algorithm, e.g. [overrides.bcq] batch_size = 100")


def _check_unique(name: str, values: Sequence[Any]) -> None:
    """Two equal values would train the same run twice under one run key (``-0`` equals ``0``)."""
    seen: dict[Any, Any] = {}
    for v in values:
        key = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
        if key in seen:
            same = f"{v!r} twice" if repr(seen[key]) == repr(v) else f"{seen[key]!r} and {v!r}, the same value"
            raise ConfigError(f"{name} lists {same}; each run would train twice under one run key")
        seen[key] = v


def _shown(values: Any) -> str:
    return repr(list(values)) if isinstance(values, tuple) else repr(values)


# Fields that only one kind of spec reads: given to the other kind they would be ignored.
_KIND_ONLY = {
    "offline": ("datasets", "algorithms", "shifts", "terminal_modes", "scales", "gamma"),
    "online": ("envs", "arms"),
}


def load_spec(path: str | os.PathLike[str], *, max_runs: int | None = None) -> SweepSpec:
    """Read and check a spec; one that expands to more than ``max_runs`` runs is refused before expansion."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such sweep spec") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a sweep spec (a TOML file)") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason}); a sweep "
                          "spec is a TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the sweep spec ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except RecursionError:
        raise ConfigError(f"{path}: not a usable sweep spec (nested too deeply)") from None
    fields = {f.name for f in dataclasses.fields(SweepSpec)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ConfigError(f"{path}: unknown field '{unknown[0]}' (allowed: {', '.join(sorted(fields))})")
    for kind, names in _KIND_ONLY.items():
        other = next(k for k in KINDS if k != kind)
        given = [n for n in names if n in raw]
        if raw.get("kind") == other and given:
            raise ConfigError(f"{path}: '{given[0]}' applies to {kind} specs; this spec is kind = '{other}'")
    if not isinstance(raw.get("budget", {}), dict):
        raise ConfigError(f"{path}: budget must be a table ([budget] steps = ...), got {raw['budget']!r}")
    if not isinstance(raw.get("overrides", {}), dict):
        raise ConfigError(f"{path}: overrides must be a table ([overrides.ALGO] ...), got {raw['overrides']!r}")
    try:
        arms_raw = raw.pop("arms", [])
        if not isinstance(arms_raw, list) or not all(isinstance(a, dict) for a in arms_raw):
            raise ConfigError(f"arms must be a list of tables ([[arms]] label = ..., algo = ...), got {arms_raw!r}")
        arms = tuple(Arm(**a) for a in arms_raw)
        tuple_fields = ("seeds", "datasets", "algorithms", "shifts", "terminal_modes", "scales", "envs")
        for name in tuple_fields:
            if name in raw:
                if not isinstance(raw[name], list):
                    raise ConfigError(f"{name} must be a list, e.g. {name} = [...], got {raw[name]!r}")
                raw[name] = tuple(raw[name])
        raw.setdefault("name", path.stem)
        spec = SweepSpec(arms=arms, **raw)
        if max_runs is not None:
            check_size(spec, max_runs)
        return spec
    except TypeError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


# -- expansion --------------------------------------------------------------------------
MAX_RUNS = 5000
"""Default cap on the runs one spec may expand to (``--max-runs``): a typo such as ``seeds = [0, ..., 9999]``
would otherwise plan for minutes and gigabytes before the first job."""


def spec_size(spec: SweepSpec) -> int:
    """How many single runs ``expand(spec)`` gives, computed without expanding."""
    if spec.kind == "offline":
        return math.prod(len(x) for x in (spec.datasets, spec.algorithms, spec.terminal_modes, spec.scales,
                                          spec.seeds, spec.shifts))
    return len(spec.envs) * len(spec.arms) * len(spec.seeds)


def check_size(spec: SweepSpec, max_runs: int) -> None:
    n = spec_size(spec)
    if n > max_runs:
        raise ConfigError(f"spec '{spec.name}' expands to {n:,} runs, more than the limit of {max_runs:,}; "
                          "split the spec or raise --max-runs")
@dataclass(frozen=True, kw_only=True)
class Job:
    """One process: a group of runs (offline: several shifts batched) with their run keys."""

    kind: str
    params: Mapping[str, Any]
    """Keyword arguments of :class:`OfflineRunConfig`/:class:`OnlineRunConfig` (JSON-able)."""
    run_keys: tuple[str, ...]
    """One per member/policy, in member order."""
    labels: tuple[str, ...]
    allow_reshift: bool = False
    """The spec's permission to shift relabeled data; not part of :attr:`key` (it changes no number)."""

    @property
    def key(self) -> str:
        return config_hash({"kind": self.kind, "params": self.params})

    def describe(self) -> str:
        p = self.params
        where = p.get("dataset") or p.get("env_id")
        seed = p["seed"] if "seed" in p else p["trainer"]["seed"]
        mode = f" mode={p['terminal_mode']}" if isinstance(p.get("terminal_mode"), str) else ""
        return f"{p['algo']} {where}{mode} seed={seed} {','.join(self.labels)}"


def run_key(single: Mapping[str, Any]) -> str:
    return config_hash(single)


def expand(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every single run of the spec as a JSON-able dict (what the run key hashes)."""
    runs: list[dict[str, Any]] = []
    budget = dict(spec.budget)
    if spec.kind == "offline":
        for ds in spec.datasets:
            for algo in spec.algorithms:
                for mode in spec.terminal_modes:
                    for k in spec.scales:
                        for seed in spec.seeds:
                            for b in spec.shifts:
                                runs.append(
                                    {
                                        "kind": "offline",
                                        "dataset": ds,
                                        "algo": algo,
                                        "preset": spec.preset,
                                        "overrides": dict(spec.overrides.get(algo, {})),
                                        "terminal_mode": mode,
                                        "gamma": spec.gamma,
                                        "scale": float(k),
                                        "shift": float(b),
                                        "seed": int(seed),
                                        "budget": budget,
                                        "device": spec.device,
                                    }
                                )
    else:
        for env in spec.envs:
            for arm in spec.arms:
                for seed in spec.seeds:
                    runs.append(
                        {
                            "kind": "online",
                            "env_id": env,
                            "algo": arm.algo,
                            "label": arm.label,
                            "preset": spec.preset,
                            "overrides": {**dict(spec.overrides.get(arm.algo, {})), **dict(arm.overrides)},
                            "seed": int(seed),
                            "budget": budget,
                            "device": spec.device,
                        }
                    )
    return runs


# Fields a run can be selected by with ``--only FIELD=V1,V2`` (``env`` is an alias of ``env_id``).
ONLY_FIELDS = ("dataset", "env_id", "algo", "label", "terminal_mode", "seed", "shift", "scale")


def parse_only(items: Sequence[str] | None) -> dict[str, tuple[str, ...]]:
    """``["env=Hopper-v5", "label=TD3,RRS K=3"]`` -> ``{"env_id": ("Hopper-v5",), "label": ("TD3", "RRS K=3")}``."""
    out: dict[str, tuple[str, ...]] = {}
    for item in items or ():
        name, sep, values = item.partition("=")
        name = {"env": "env_id"}.get(name.strip(), name.strip())
        if not sep or not values.strip():
            raise ConfigError(f"--only: expected FIELD=VALUE[,VALUE...], got '{item}'")
        if name not in ONLY_FIELDS:
            raise ConfigError(f"--only: unknown field '{name}' (choose from env, {', '.join(ONLY_FIELDS)})")
        out[name] = out.get(name, ()) + tuple(v.strip() for v in values.split(",") if v.strip())
    return out


def _matches(single: Mapping[str, Any], only: Mapping[str, Sequence[str]]) -> bool:
    for name, values in only.items():
        have = single.get(name)
        if isinstance(have, (int, float)) and not isinstance(have, bool):
            try:
                if not any(math.isclose(float(have), float(v)) for v in values):
                    return False
            except ValueError:
                return False
        elif str(have) not in values:
            return False
    return True


def select(spec: SweepSpec, only: Mapping[str, Sequence[str]] | None = None) -> list[dict[str, Any]]:
    """The spec's runs, restricted to those matching every ``only`` field (any of its values).

    A selection is a slice of the same sweep: its runs have the same keys as in the full spec,
    so running the rest later skips them. Each value must match some run (a typo is an error).
    """
    runs = expand(spec)
    if not only:
        return runs
    for name, values in only.items():
        for v in values:
            if not any(_matches(r, {name: (v,)}) for r in runs):
                raise ConfigError(f"--only {name}={v}: no run of spec '{spec.name}' has it")
    return [r for r in runs if _matches(r, only)]


def plan(spec: SweepSpec, results: str | os.PathLike[str], only: Mapping[str, Sequence[str]] | None = None, *,
         stale: list[str] | None = None, damaged: list[Path] | None = None) -> tuple[list[Job], int]:
    """Jobs for the (selected) runs not yet completed, and how many were skipped as done.

    A run counts as done only when its index entry says ``completed`` *and* its run record
    exists, loads and says ``completed`` under the same run key: the files, not the index,
    are the truth (a deleted or damaged ``runs/<key>/`` is trained again, and its key is
    appended to ``stale``; record files that do not load are appended to ``damaged``).
    """
    index = Path(results) / "index"
    todo, skipped = [], 0
    groups: dict[str, list[dict[str, Any]]] = {}
    found: dict[Path, _Scan] = {}
    for single in select(spec, only):
        key = run_key(single)
        entry = _index_entry(index / f"{key}.idx")
        if entry is not None and entry.get("status") == "completed":
            if _record_done(Path(results), entry, found):
                skipped += 1
                continue
            if stale is not None:
                stale.append(key)
            if damaged is not None:
                damaged.extend(p for scan in found.values() for p in scan.damaged if p not in damaged)
        single = {**single, "_key": key}
        if single["kind"] == "offline":
            # One process per (dataset, algorithm, seed, ...): its shifts and terminal modes are members.
            g = config_hash({k: v for k, v in single.items() if k not in ("shift", "terminal_mode", "_key")})
        else:
            g = key
        groups.setdefault(g, []).append(single)
    # Seed-major order: an interrupted sweep leaves every cell with the same number of seeds
    # (a few seeds of everything) rather than every seed of the first cells.
    ordered = sorted(groups.values(), key=lambda members: members[0]["seed"])  # stable within a seed
    for members in ordered:
        for part in _keep_started_modes(members, Path(results)):
            todo.append(dataclasses.replace(_job(part), allow_reshift=spec.allow_reshift))
    return todo, skipped


def _keep_started_modes(members: list[dict[str, Any]], results: Path) -> list[list[dict[str, Any]]]:
    """An offline group's members, split where a terminal mode has a job of its own under way.

    Sweeps before per-member terminal modes ran one job per mode; a mode whose single-mode job
    folder already holds checkpoints stays that job, so that it resumes instead of starting
    over inside the merged one (the members' run keys are the same either way).
    """
    modes = list(dict.fromkeys(m.get("terminal_mode") for m in members))
    if members[0]["kind"] != "offline" or len(modes) < 2:
        return [members]
    from offshift.trainer import list_checkpoints

    started: list[list[dict[str, Any]]] = []
    rest: list[list[dict[str, Any]]] = []
    for mode in modes:
        part = [m for m in members if m["terminal_mode"] == mode]
        (started if list_checkpoints(results / "runs" / _job(part).key) else rest).append(part)
    return started + ([[m for part in rest for m in part]] if rest else [])


def _index_entry(path: Path) -> dict[str, Any] | None:
    try:
        entry = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):  # missing, unreadable, not JSON (UnicodeDecodeError is one)
        return None
    return entry if isinstance(entry, dict) else None


def _index_status(path: Path) -> str | None:
    entry = _index_entry(path)
    return None if entry is None else entry.get("status")


@dataclass
class _Scan:
    """The run records of one job folder: run key of each completed policy, files that do not load."""

    done: dict[int, str] = field(default_factory=dict)
    damaged: list[Path] = field(default_factory=list)


def _record_done(results: Path, entry: Mapping[str, Any], cache: dict[Path, _Scan]) -> bool:
    """Does the job folder an index entry points to hold a valid, completed record of its policy?

    Entries name the folder and the policy index; newer ones also the record's own run key.
    """
    from offshift.atomic import OutputError
    from offshift.records import RecordError, RecordReadError, RunRecord

    rel, policy = entry.get("record"), entry.get("policy_index")
    if not isinstance(rel, str) or Path(rel).is_absolute() or ".." in Path(rel).parts or not isinstance(policy, int):
        return False
    folder = results / rel / "records"
    if folder not in cache:
        scan = cache[folder] = _Scan()
        for f in sorted(folder.glob("*.json")) if folder.is_dir() else ():
            try:
                rec = RunRecord.load(f)
            except RecordReadError as exc:  # never set aside a record the disk failed to read
                raise OutputError(f"{exc}; it is left as it is: fix the cause and run the sweep again") from None
            except RecordError:
                scan.damaged.append(f)
                continue
            if rec.status == "completed" and rec.final is not None:
                scan.done[rec.policy_index] = rec.run_key
    have = cache[folder].done.get(policy)
    return have is not None and entry.get("record_key", have) == have


def _job(members: Sequence[Mapping[str, Any]]) -> Job:
    first = members[0]
    b = first["budget"]
    if first["kind"] == "offline":
        modes = [m["terminal_mode"] for m in members]
        params = {
            "algo": first["algo"],
            "dataset": first["dataset"],
            "preset": first["preset"],
            "overrides": first["overrides"],
            "shifts": [m["shift"] for m in members],
            "scale": first["scale"],
            "terminal_mode": modes[0] if len(set(modes)) == 1 else modes,
            "gamma": first["gamma"],
            "trainer": {
                "steps": int(b["steps"]),
                "seed": first["seed"],
                "eval_every": int(b.get("eval_every", 0)),
                "eval_episodes": int(b.get("eval_episodes", 10)),
                "checkpoint_every": int(b.get("checkpoint_every", b.get("eval_every", 0))),
                "device": first["device"],
            },
        }
        labels = tuple(f"{m['shift']:+g}" if len(set(modes)) == 1 else f"{m['terminal_mode']} {m['shift']:+g}"
                       for m in members)
    else:
        params = {
            "algo": first["algo"],
            "env_id": first["env_id"],
            "steps": int(b["steps"]),
            "seed": first["seed"],
            "preset": first["preset"],
            "overrides": first["overrides"],
            "eval_every": int(b.get("eval_every", 5000)),
            "eval_episodes": int(b.get("eval_episodes", 10)),
            "checkpoint_every": int(b.get("checkpoint_every", b.get("eval_every", 5000))),
            "device": first["device"],
        }
        labels = (first["label"],)
    return Job(kind=first["kind"], params=params, run_keys=tuple(m["_key"] for m in members), labels=labels)


# -- running one job --------------------------------------------------------------------
LOCK_WRITE_GRACE_S = 60.0
"""An unreadable (empty or partly written) lock file older than this is taken as stale."""


class _Lock:
    """An exclusive lock file; a lock left by a dead process on this host is taken over."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.held = False

    def acquire(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if self._stale() and self._take_over():
                    continue
                return False
            with os.fdopen(fd, "w") as f:
                json.dump({"pid": os.getpid(), "host": socket.gethostname(), "time": time.time()}, f)
            self.held = True
            return True
        return False

    def _take_over(self) -> bool:
        """Remove a stale lock -- unless another sweep took it over since it was judged stale.

        Judging and removing are two steps: sweep B could judge the old lock stale, sweep C take
        it over, and B then remove C's fresh lock. So both happen under ``flock`` on the run
        folder (no extra file), and the lock is judged again there. Returns whether it was removed.
        """
        try:
            import fcntl
        except ImportError:  # not POSIX: judge and remove without the guard
            fcntl = None  # type: ignore[assignment]
        fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            if fcntl is not None:
                fcntl.flock(fd, fcntl.LOCK_EX)
            if not self._stale():
                return False  # taken over meanwhile (or gone): not ours to remove
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
            return True
        finally:
            os.close(fd)  # closing releases the flock

    def _stale(self) -> bool:
        try:
            info = json.loads(self.path.read_text())
        except FileNotFoundError:
            return False  # just removed
        except (json.JSONDecodeError, UnicodeDecodeError):
            # Being written right now -- or left empty by a process that died between creating
            # and writing it: that one is stale once it is older than any write could take.
            try:
                return time.time() - self.path.stat().st_mtime > LOCK_WRITE_GRACE_S
            except FileNotFoundError:
                return False
        if info.get("host") != socket.gethostname():
            return False
        try:
            os.kill(int(info["pid"]), 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
        return False

    def release(self) -> None:
        if self.held:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
            self.held = False


class SweepStopped(OffshiftError):
    """A failure no later run can avoid (a full disk): the sweep stops rather than fail every job."""


def _disk_full(exc: BaseException) -> OSError | None:
    """The OSError in ``exc``'s chain of causes that says no later job can write either (a full,
    over-quota or read-only results folder), if any."""
    from offshift.atomic import unwritable

    return unwritable(exc)


def run_job(job: Job | Mapping[str, Any], results: str, threads: int = 1, command: str | None = None) -> dict[str, Any]:
    """Train one job under ``results/runs/<job key>/``; write its index entries.

    A failed run is recorded as failed and returned; only Ctrl-C and a full disk
    (:class:`SweepStopped`) raise.
    """
    if not isinstance(job, Job):
        job = Job(**job)
    import torch

    torch.set_num_threads(max(1, int(threads)))
    out = Path(results) / "runs" / job.key
    index = Path(results) / "index"
    lock = _Lock(out / ".lock")
    if not lock.acquire():
        return {"job": job.key, "status": "busy"}
    try:
        entries = [_index_entry(index / f"{k}.idx") for k in job.run_keys]
        if all(e is not None and e.get("status") == "completed" and _record_done(Path(results), e, {})
               for e in entries):
            return {"job": job.key, "status": "elsewhere"}  # finished by another sweep meanwhile
        try:
            records = _train(job, out, command, allow_reshift=job.allow_reshift)
            statuses = [r.status for r in records]
            for key, rec in zip(job.run_keys, records):
                write_json_atomic(
                    index / f"{key}.idx",
                    {"status": rec.status, "record": str(Path("runs") / job.key), "policy_index": rec.policy_index,
                     "record_key": rec.run_key, "labels": list(job.labels), "error": rec.error},
                )
            status = "completed" if all(s == "completed" for s in statuses) else "failed"
            return {"job": job.key, "status": status}
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # a failed run must not stop the sweep ...
            full = _disk_full(exc)
            if full is not None and full.errno in (errno.ENOSPC, errno.EDQUOT):  # a full disk fails every later run
                raise SweepStopped(f"sweep stopped: no space left on the device holding {results} ({full}); "
                                   "completed runs are kept, free some space and run the sweep again") from None
            if full is not None:
                raise SweepStopped(f"sweep stopped: cannot write under {results} ({full}); completed runs are kept, "
                                   "make the folder writable and run the sweep again") from None
            msg = f"{type(exc).__name__}: {exc}"
            for key in job.run_keys:
                write_json_atomic(index / f"{key}.idx", {"status": "failed", "record": str(Path("runs") / job.key),
                                                          "labels": list(job.labels), "error": msg})
            write_text_atomic(out / "error.txt", traceback.format_exc())
            return {"job": job.key, "status": "failed", "error": msg}
    finally:
        lock.release()


def _train(job: Job, out: Path, command: str | None, *, allow_reshift: bool = False) -> list[Any]:
    p = dict(job.params)
    p["overrides"] = _tuples(p["overrides"])
    if job.kind == "offline":
        from offshift.offline import OfflineRunConfig, train_offline
        from offshift.trainer import TrainerConfig

        trainer = TrainerConfig(**p.pop("trainer"))  # the batch size is the algorithm config's
        run = OfflineRunConfig(trainer=trainer, **{**p, "shifts": tuple(p["shifts"])})
        return train_offline(run, out, resume=True, progress=False, command=command, allow_reshift=allow_reshift)
    from offshift.online import OnlineRunConfig, train_online

    return train_online(OnlineRunConfig(**p), out, resume=True, progress=False, command=command)


def _tuples(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """TOML/JSON lists as the tuples Config fields take (``actor_hidden = [64, 64]``)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in dict(overrides).items()}


# -- executors --------------------------------------------------------------------------
def threads_per_worker(threads: int | None = None) -> int:
    """Torch threads per job: ``threads`` when given, else 1.

    One thread is the default because the offline and online nets here are small: measured
    on two cores, BCQ (small preset) ran several times slower with two threads than with
    one as soon as anything else used the machine. Fill the cores with ``--workers``.
    """
    if threads is not None:
        if threads < 1:
            raise ConfigError(f"threads must be >= 1, got {threads}")
        return threads
    return 1


_STARTED: Any = None
"""In a pool worker: the queue on which it says which job (its index in the pool's list) it starts."""


def _run_started(index: int, runner: Callable[..., dict[str, Any]], *args: Any) -> dict[str, Any]:
    """Say that job ``index`` starts (so a pool broken by a dying worker can tell who ran), then run it."""
    if _STARTED is not None:
        _STARTED.put(index)
    return runner(*args)


def _worker_init(parent: int, started: Any = None) -> None:
    """Make a pool worker die with the sweep that started it.

    A ``kill -9`` of the sweep gives its pool no chance to stop the workers, and the jobs
    already queued to them would still start. On Linux the kernel sends the worker SIGKILL
    when its parent dies (``PR_SET_PDEATHSIG``); elsewhere (and for the race where the parent
    died before this ran) a watchdog thread exits as soon as the parent is gone. A killed job
    resumes from its last checkpoint on the next sweep (its lock is stale then).
    """
    import signal
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=watch, name="offshift-parent-watch", daemon=True).start()
    global _STARTED
    _STARTED = started


POOL_RESTARTS = 3
"""How often a job may kill the worker it runs alone in before the sweep reports it failed."""


def run_local(jobs: Sequence[Job], results: str, *, workers: int = 1, threads: int | None = None,
              command: str | None = None,
              on_result: Callable[[dict[str, Any]], None] | None = None,
              runner: Callable[..., dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Run jobs in ``workers`` local processes (in this process when ``workers == 1``).

    A worker that dies (killed by the system, e.g. for memory) breaks the whole pool, and the
    pool terminates the other running jobs. Those that were running are then run again one at a
    time, each in a pool of its own (resuming from their checkpoints: their locks are stale); a
    job that kills its lone worker :data:`POOL_RESTARTS` times is reported failed, and the rest go
    on in a shared pool again.
    ``runner`` replaces :func:`run_job` (a module-level function, for tests).
    """
    run = runner or run_job
    threads = threads_per_worker(threads)
    out: list[dict[str, Any]] = []
    if workers <= 1:
        for job in jobs:
            r = run(job, results, threads, command)
            out.append(r)
            if on_result:
                on_result(r)
        return out
    import multiprocessing as mp
    import queue as queue_mod
    from collections import Counter
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")
    order = {id(j): n for n, j in enumerate(jobs)}

    def pool_run(batch: list[Job], n_workers: int, started_q: Any) -> tuple[list[Job], list[Job]]:
        """Run ``batch``. Returns what a broken pool left unfinished, and which of those had started."""
        unfinished: list[Job] = []
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_worker_init,
                                 initargs=(os.getpid(), started_q)) as pool:
            futures = {pool.submit(_run_started, i, run, dataclasses.asdict(j), results, threads, command): j
                       for i, j in enumerate(batch)}
            try:
                for fut in as_completed(futures):
                    try:
                        r = fut.result()
                    except BrokenProcessPool:
                        unfinished.append(futures[fut])
                        continue
                    out.append(r)
                    if on_result:
                        on_result(r)
            except BaseException:  # a stopped sweep starts no queued job (the running ones finish)
                for fut in futures:
                    fut.cancel()
                raise
        began: set[int] = set()
        while True:
            try:
                began.add(started_q.get_nowait())
            except queue_mod.Empty:
                break
        unfinished.sort(key=lambda j: order[id(j)])  # the plan's (seed-major) order
        ran = {id(batch[i]) for i in began}
        return unfinished, [j for j in unfinished if id(j) in ran]

    deaths: Counter[str] = Counter()
    pending = list(jobs)
    # A manager's queue: a worker's "started" reaches it before the job runs, even if the worker is then killed.
    with ctx.Manager() as manager:
        started_q = manager.Queue()
        while pending:
            unfinished, ran = pool_run(pending, workers, started_q)
            if not unfinished:
                break
            # The pool broke: a worker died, and the pool took the other running jobs with it.
            # Each job that was running is run again alone: one that dies there is the one to charge.
            suspects = ran or unfinished  # none known: every unfinished job is a suspect
            print(f"sweep: a worker process died (killed by the system, e.g. out of memory); the {len(suspects)} "
                  f"job(s) that were running go on one at a time, then the other {len(unfinished) - len(suspects)}; "
                  "an interrupted job resumes from its last checkpoint", file=sys.stderr, flush=True)
            for job in suspects:
                while pool_run([job], 1, started_q)[0]:  # it broke its own pool
                    deaths[job.key] += 1
                    if deaths[job.key] >= POOL_RESTARTS:
                        r = {"job": job.key, "status": "failed",
                             "error": f"its worker process died {POOL_RESTARTS} times when it ran alone; run the "
                                      "sweep again to resume it (check memory: dmesg, --workers 1)"}
                        out.append(r)
                        if on_result:
                            on_result(r)
                        break
            isolated = {id(j) for j in suspects}
            pending = [j for j in unfinished if id(j) not in isolated]
    return out


def run_ray(jobs: Sequence[Job], results: str, *, address: str | None = None, threads: int = 1,
            command: str | None = None,
            on_result: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run jobs as Ray tasks (``num_cpus=threads`` each) on a running cluster or a local instance.

    Every worker must see ``results`` as a shared filesystem path (the records are files).
    """
    try:
        import ray
    except ModuleNotFoundError:
        raise ConfigError("the ray executor needs Ray: pip install 'offshift[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:
            # A private local instance: loopback only, no dashboard.
            ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False, log_to_driver=False,
                     _node_ip_address="127.0.0.1")
        started = True
    try:
        task = ray.remote(num_cpus=threads)(run_job)
        pending = {task.remote(dataclasses.asdict(j), results, threads, command): j for j in jobs}
        out = []
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                r = ray.get(ref)
                out.append(r)
                if on_result:
                    on_result(r)
        return out
    finally:
        if started:
            ray.shutdown()


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def progress_line(name: str, result: Mapping[str, Any], counts: Mapping[str, int], total: int, elapsed: float) -> str:
    """One log line for a finished job: what it was, how it ended, the sweep's counts and a rough ETA."""
    finished = sum(counts.values())
    eta = f", ETA {_duration(elapsed / finished * (total - finished))}" if 0 < finished < total else ""
    status = result.get("status", "failed")
    return (f"sweep {name}: job {result.get('job')} {status} [{finished}/{total} jobs: "
            f"{counts.get('completed', 0)} done, "
            f"{counts.get('failed', 0)} failed, {counts.get('busy', 0) + counts.get('elsewhere', 0)} held elsewhere; "
            f"elapsed {_duration(elapsed)}{eta}]")


def sweep(spec_path: str | os.PathLike[str], results: str | os.PathLike[str], *, workers: int = 1,
          threads: int | None = None, executor: str = "local", address: str | None = None, command: str | None = None,
          progress: bool | None = None, dry_run: bool = False,
          only: Mapping[str, Sequence[str]] | None = None, max_runs: int = MAX_RUNS) -> dict[str, Any]:
    """Plan and run a sweep (or the slice ``only`` selects); return counts and the jobs' results.

    Before the first job: the spec's size is checked against ``max_runs``, the results folder
    must be a writable folder, and every dataset (offline) or env and algorithm (online) the
    jobs need is loaded once, so a typo or a bad file fails here with one line, not in each job.
    """
    spec = load_spec(spec_path, max_runs=max_runs)
    results = str(results)
    _check_results_folder(Path(results), create=not dry_run)
    stale: list[str] = []
    damaged: list[Path] = []
    jobs, skipped = plan(spec, results, only, stale=stale, damaged=damaged)
    check_inputs(spec, jobs, spec_path)
    total_runs = sum(len(j.run_keys) for j in jobs) + skipped
    summary: dict[str, Any] = {"spec": spec.name, "runs": total_runs, "skipped": skipped, "jobs": len(jobs),
                               "stale": stale}
    if stale:
        print(f"sweep {spec.name}: {len(stale)} run(s) marked completed in {results}/index have no valid completed "
              "record under runs/ (deleted or damaged); training them again", file=sys.stderr)
    if damaged and not dry_run:  # set aside, not deleted: readers skip them, and nothing is lost
        for f in damaged:
            f.replace(f.with_name(f.name + ".damaged"))
        print(f"sweep {spec.name}: set aside {len(damaged)} damaged record(s) as *.json.damaged: "
              + ", ".join(str(f) for f in damaged[:3]) + (" ..." if len(damaged) > 3 else ""), file=sys.stderr)
    if dry_run:
        summary["plan"] = [j.describe() for j in jobs]
        return summary
    from tqdm.auto import tqdm

    counts = {"completed": 0, "failed": 0, "busy": 0, "elsewhere": 0}
    bar = tqdm(total=len(jobs), unit="job", desc=f"sweep {spec.name}",
               disable=(not progress) if progress is not None else None)

    # Without a terminal (nohup, a CI log) the bar is off; print one plain line per finished job instead.
    log_lines = progress is None and bar.disable
    started = time.monotonic()

    def on_result(r: Mapping[str, Any]) -> None:
        counts[r["status"] if r["status"] in counts else "failed"] += 1
        bar.update(1)
        left = len(jobs) - sum(counts.values())
        bar.set_postfix(done=counts["completed"], failed=counts["failed"], busy=counts["busy"] + counts["elsewhere"],
                        left=left)
        if r["status"] == "failed":
            tqdm.write(f"job {r['job']} failed: {r.get('error', 'see its run record')}", file=sys.stderr)
        if log_lines:
            print(progress_line(spec.name, r, counts, len(jobs), time.monotonic() - started), file=sys.stderr,
                  flush=True)

    try:
        if executor == "local":
            res = run_local(jobs, results, workers=workers, threads=threads, command=command, on_result=on_result)
        elif executor == "ray":
            res = run_ray(jobs, results, address=address, threads=threads_per_worker(threads), command=command,
                          on_result=on_result)
        else:
            raise ConfigError(f"executor must be 'local' or 'ray', got '{executor}'")
    finally:
        bar.close()
    summary.update(counts)
    summary["results"] = res
    return summary


def _check_results_folder(results: Path, *, create: bool) -> None:
    """The results folder must be a folder this process can write (a probe file: root ignores modes)."""
    from offshift.atomic import OutputError, check_writable

    if results.exists() and not results.is_dir():
        raise ConfigError(f"--results {results}: is a file, expected a results folder")
    if create:
        try:
            check_writable(results / "index", "results folder")
        except OutputError as exc:
            raise OutputError(f"--results {exc}") from None


def check_inputs(spec: SweepSpec, jobs: Sequence[Job], spec_path: str | os.PathLike[str] = "spec") -> None:
    """Load each dataset the offline jobs train on once (and check the double-shift rule), make each
    online env once and check it suits each arm's algorithm; raise the first problem, naming the spec."""
    from offshift.errors import DatasetError

    shifting: dict[str, bool] = {}
    online: dict[str, set[str]] = {}
    configs: set[str] = set()
    for j in jobs:
        p = j.params
        if j.kind == "offline" and p["algo"] not in configs:  # presets and overrides make a valid Config
            configs.add(p["algo"])
            try:
                from offshift.algos.registry import check_overrides, make_config

                check_overrides(p["algo"], _tuples(p["overrides"]), flag="")
                make_config(p["algo"], p["preset"], _tuples(p["overrides"]))
            except ConfigError as exc:
                raise ConfigError(f"{spec_path}: overrides.{p['algo']}: {exc}") from None
        if j.kind == "offline":
            moves = float(p["scale"]) != 1.0 or any(float(b) != 0.0 for b in p["shifts"])
            shifting[p["dataset"]] = shifting.get(p["dataset"], False) or moves
        else:
            online.setdefault(p["env_id"], set()).add(p["algo"])
    if shifting:
        from offshift.data.io import load
        from offshift.relabel import check_reshift

        for ds, moves in shifting.items():
            try:
                data = load(ds)
            except DatasetError as exc:
                raise DatasetError(f"{spec_path}: datasets: {exc}") from None
            check_reshift(data.meta, shifting=moves, allow=spec.allow_reshift, where=data.meta.source or ds,
                          how="set allow_reshift = true in the spec")
            if len(data) == 0:
                raise DatasetError(f"{spec_path}: datasets: {data.meta.source or ds}: has no transitions")
            del data
    if online:
        from offshift.algos.registry import spec as algorithm_spec
        from offshift.envs import env_spaces, make_env

        for env_id, algos in online.items():
            try:
                env = make_env(env_id)
            except ConfigError as exc:
                raise ConfigError(f"{spec_path}: envs: {exc}") from None
            try:
                spaces = env_spaces(env)
            finally:
                env.close()
            for algo in sorted(algos):
                try:
                    algorithm_spec(algo, kind="online").check_spaces(spaces, env_id)
                except ConfigError as exc:
                    raise ConfigError(f"{spec_path}: arms: {exc}") from None

