"""RunRecord: everything needed to trust and repeat one number, as one JSON file per run.

**One record per policy, written by the process that trained it.** A shift sweep
(``--shifts 0,1,8``) trains M agents in one process as one vectorized model; it writes M
records, record m holding member m's shift, curve and scores. Reasons:

* the leaderboard aggregates per (dataset, algorithm, shift, terminal mode, seed); a
  per-member record *is* one such cell, so it reads records flat, with no unpacking of
  batched files and no special case for how a number was produced;
* member m of a batched run reproduces the single run with shift ``b_m`` (tested by the
  algorithms), so its record carries the same ``run_key`` as that single run would --
  the hash of the single-run-equivalent config -- and a sweep can skip a shift already
  done either way;
* ``group_key`` (the hash of the whole process config, also the checkpoint's key) and
  ``members``/``policy_index`` keep the batch visible: records that share a group saw the
  same minibatches, which makes their comparison paired.

Where the policies are not one per shift (RRS: K shifted critics behind one actor) the
process writes one record per *policy* (``num_policies`` of them, usually one), with
``shift = None`` and the critics' shifts in ``shifts``.

Records are written atomically (:mod:`offshift.atomic`): a reader never sees half a file,
and two processes writing the same path leave one complete record.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import hashlib
import json
import math
import os
import platform
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offshift import __version__
from offshift.atomic import write_json_atomic
from offshift.errors import OffshiftError

SCHEMA_VERSION = 1
STATUSES = ("running", "completed", "failed", "interrupted")
PACKAGES = ("torch", "numpy", "gymnasium", "minari", "mujoco", "h5py")


class RecordError(OffshiftError):
    """A run record file is missing, unreadable or not a run record."""


class RecordReadError(RecordError):
    """The file could not be read now (an I/O or permission error): not evidence that it is damaged."""


# -- pieces -----------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class EvalPoint:
    """One evaluation of one policy: raw returns of every episode and their summary."""

    step: int
    mean_return: float
    std_return: float
    normalized_score: float | None
    returns: tuple[float, ...]
    lengths: tuple[int, ...]


@dataclass(frozen=True, kw_only=True)
class TrainEpisode:
    """An episode the online collector finished during training (raw task return)."""

    step: int
    episode_return: float
    length: int


@dataclass(frozen=True, kw_only=True)
class DatasetInfo:
    dataset_id: str | None
    """Minari id or card name, when the data has one."""
    source: str | None
    """Path or id it was loaded from."""
    checksum: str
    """:meth:`Transitions.checksum` of the data as loaded (before the buffer's relabel)."""
    env_id: str | None
    transitions: int
    episodes: int


@dataclass(frozen=True, kw_only=True)
class CodeVersion:
    version: str
    """``offshift.__version__``."""
    commit: str | None
    """Git commit of the source tree, None outside a checkout."""
    dirty: bool | None
    """True when tracked files had uncommitted changes (the commit alone does not say what ran).
    Untracked files (results folders inside the checkout) do not count."""


@dataclass(frozen=True, kw_only=True)
class RunRecord:
    """One trained policy's run. Numbers are raw environment returns unless named ``normalized``."""

    # identity
    run_key: str
    """Hash of the single-run-equivalent config (what a sweep keys on)."""
    group_key: str
    """Hash of the whole process config (shared by the members of one batched run)."""
    algorithm: str
    kind: str
    """``offline`` or ``online``."""
    env_id: str
    preset: str | None = None
    algo_config: Mapping[str, Any] = field(default_factory=dict)
    trainer_config: Mapping[str, Any] = field(default_factory=dict)
    dataset: DatasetInfo | None = None
    # the shift
    shift: float | None = 0.0
    """This policy's reward shift b (None where a policy mixes shifted critics, e.g. RRS)."""
    shifts: tuple[float, ...] = (0.0,)
    """Every member's shift in the process, in member order."""
    scale: float = 1.0
    reward_transform: Mapping[str, Any] | None = None
    """``{"scale": K, "shift": B, "relabels": n}``: the agent trained on ``K·r + B`` of the data before any
    relabel -- the provenance chain's relabels composed with this policy's own ``scale``/``shift``
    (``shift`` alone is this run's b). None in records written before offshift recorded it."""
    terminal_mode: str = "plain"
    gamma: float | None = None
    shift_via: str = "relabel"
    """``relabel`` (rewards k·r+b in the buffer) or ``init`` (raw rewards, Q offset −b/(1−γ))."""
    seed: int = 0
    policy_index: int = 0
    num_policies: int = 1
    members: int = 1
    device: str = "cpu"
    # evaluation
    references: Mapping[str, Any] | None = None
    """``{"min_score", "max_score", "source"}`` of the normalized score, None when unknown."""
    eval_env: str | None = None
    eval_seeds: tuple[int, ...] = ()
    """Reset seed of each evaluation episode (the same at every evaluation of the run)."""
    curve: tuple[EvalPoint, ...] = ()
    final: EvalPoint | None = None
    """The evaluation at the last step of a completed run; None otherwise."""
    best: EvalPoint | None = None
    """The curve's point with the highest mean return."""
    train_episodes: tuple[TrainEpisode, ...] = ()
    # outcome
    status: str = "running"
    error: str | None = None
    steps_done: int = 0
    env_steps: int = 0
    wall_time_s: float = 0.0
    updates_per_s: float | None = None
    """Gradient updates per second of training time (evaluation and checkpoints excluded)."""
    # provenance
    code: CodeVersion | None = None
    packages: Mapping[str, str | None] = field(default_factory=dict)
    machine: Mapping[str, Any] = field(default_factory=dict)
    command: str | None = None
    created: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)
    schema: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got '{self.status}'")
        # Free-form mappings are stored as their JSON form (tuples -> lists, ...), so that a
        # record read back compares equal to the one written.
        for name in ("algo_config", "trainer_config", "references", "reward_transform", "packages", "machine", "extra"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, json.loads(json.dumps(_jsonable(value))))

    # -- summaries ------------------------------------------------------------------
    @property
    def final_score(self) -> float | None:
        return None if self.final is None else self.final.normalized_score

    @property
    def best_score(self) -> float | None:
        return None if self.best is None else self.best.normalized_score

    @property
    def final_return(self) -> float | None:
        return None if self.final is None else self.final.mean_return

    def numbers(self) -> dict[str, Any]:
        """The deterministic content (what same seed + config must reproduce): no times, no dates."""
        d = self.to_dict()
        for k in ("wall_time_s", "updates_per_s", "created", "machine", "command", "code", "packages"):
            d.pop(k, None)
        return d

    # -- (de)serialization --------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunRecord:
        d = dict(d)
        if d.get("schema") != SCHEMA_VERSION:
            raise RecordError(f"unsupported run record schema {d.get('schema')!r} (expected {SCHEMA_VERSION})")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise RecordError(f"run record has unknown fields {sorted(unknown)}")
        missing = sorted(f.name for f in dataclasses.fields(cls) if f.name not in d and f.default is dataclasses.MISSING
                         and f.default_factory is dataclasses.MISSING)
        if missing:
            raise RecordError(f"run record lacks field '{missing[0]}'")
        _check_types(d, _RECORD_TYPES, "")
        point = lambda p: None if p is None else EvalPoint(  # noqa: E731
            step=int(p["step"]),
            mean_return=float(p["mean_return"]),
            std_return=float(p["std_return"]),
            normalized_score=None if p["normalized_score"] is None else float(p["normalized_score"]),
            returns=tuple(float(x) for x in p["returns"]),
            lengths=tuple(int(x) for x in p["lengths"]),
        )
        d["curve"] = tuple(point(p) for p in d.get("curve", ()))
        d["final"] = point(d.get("final"))
        d["best"] = point(d.get("best"))
        d["train_episodes"] = tuple(TrainEpisode(**e) for e in d.get("train_episodes", ()))
        d["shifts"] = tuple(float(x) for x in d.get("shifts", ()))
        d["eval_seeds"] = tuple(int(x) for x in d.get("eval_seeds", ()))
        if d.get("dataset") is not None:
            d["dataset"] = DatasetInfo(**d["dataset"])
        if d.get("code") is not None:
            d["code"] = CodeVersion(**d["code"])
        return cls(**d)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write atomically (replacing an older version of the same record)."""
        path = Path(path)
        write_json_atomic(path, self.to_dict(), overwrite=True)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RunRecord:
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise RecordError(f"{path}: no such run record") from None
        except OSError as exc:  # the file may be fine: the disk or the permissions failed
            raise RecordReadError(f"{path}: cannot read the run record now ({exc.strerror or exc})") from None
        except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            raise RecordError(f"{path}: not a readable run record ({exc})") from None
        except RecursionError:
            raise RecordError(f"{path}: not a run record (nested too deeply)") from None
        if not isinstance(raw, dict):
            raise RecordError(f"{path}: not a run record (top level is {type(raw).__name__})")
        try:
            return cls.from_dict(raw)
        except RecordError as exc:
            raise RecordError(f"{path}: {exc}") from None
        except (KeyError, TypeError, ValueError, RecursionError) as exc:
            raise RecordError(f"{path}: malformed run record ({type(exc).__name__}: {exc})") from None


# -- reading hostile files ----------------------------------------------------------------
# What each stored field may hold, so that a mistyped record ("seed": "9", "shift": "text") is
# a RecordError naming the field, not a record that loads wrong or a TypeError later on.
_NONFINITE = ("nan", "inf", "-inf")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) or v in _NONFINITE  # 'nan': see _jsonable


_KINDS: dict[str, tuple[Any, str]] = {
    "str": (lambda v: isinstance(v, str), "a string"),
    "str?": (lambda v: v is None or isinstance(v, str), "a string or null"),
    "int": (_is_int, "an integer"),
    "number": (_is_number, "a number"),
    "number?": (lambda v: v is None or _is_number(v), "a number or null"),
    "bool?": (lambda v: v is None or isinstance(v, bool), "true, false or null"),
    "table": (lambda v: isinstance(v, dict), "a table (JSON object)"),
    "table?": (lambda v: v is None or isinstance(v, dict), "a table (JSON object) or null"),
    "numbers": (lambda v: isinstance(v, list) and all(_is_number(x) for x in v), "a list of numbers"),
    "ints": (lambda v: isinstance(v, list) and all(_is_int(x) for x in v), "a list of integers"),
    "tables": (lambda v: isinstance(v, list) and all(isinstance(x, dict) for x in v), "a list of tables"),
}
_POINT_TYPES = {"step": "int", "mean_return": "number", "std_return": "number", "normalized_score": "number?",
                "returns": "numbers", "lengths": "ints"}
_RECORD_TYPES: dict[str, Any] = {
    "run_key": "str", "group_key": "str", "algorithm": "str", "kind": "str", "env_id": "str", "preset": "str?",
    "algo_config": "table", "trainer_config": "table",
    "dataset": ("table?", {"dataset_id": "str?", "source": "str?", "checksum": "str", "env_id": "str?",
                           "transitions": "int", "episodes": "int"}),
    "shift": "number?", "shifts": "numbers", "scale": "number", "reward_transform": "table?", "terminal_mode": "str",
    "gamma": "number?", "shift_via": "str", "seed": "int", "policy_index": "int", "num_policies": "int",
    "members": "int", "device": "str", "references": "table?", "eval_env": "str?", "eval_seeds": "ints",
    "curve": ("tables", _POINT_TYPES), "final": ("table?", _POINT_TYPES), "best": ("table?", _POINT_TYPES),
    "train_episodes": ("tables", {"step": "int", "episode_return": "number", "length": "int"}),
    "status": "str", "error": "str?", "steps_done": "int", "env_steps": "int", "wall_time_s": "number",
    "updates_per_s": "number?",
    "code": ("table?", {"version": "str", "commit": "str?", "dirty": "bool?"}),
    "packages": "table", "machine": "table", "command": "str?", "created": "str?", "extra": "table", "schema": "int",
}


def _check_types(d: Mapping[str, Any], types: Mapping[str, Any], prefix: str) -> None:
    """Raise :class:`RecordError` naming the first field whose value has the wrong type."""
    for name, spec in types.items():
        if name not in d:
            continue
        kind, inner = spec if isinstance(spec, tuple) else (spec, None)
        ok, what = _KINDS[kind]
        value = d[name]
        where = f"{prefix}{name}"
        if not ok(value):
            shown = json.dumps(value)[:60] if not isinstance(value, (dict, list)) else type(value).__name__
            raise RecordError(f"field '{where}' must be {what}, got {shown}")
        if inner is None or value is None:
            continue
        items = value if isinstance(value, list) else [value]
        for i, item in enumerate(items):
            sub = f"{where}[{i}]." if isinstance(value, list) else f"{where}."
            missing = [k for k in inner if k not in item]
            if missing:
                raise RecordError(f"field '{sub}{missing[0]}' is missing")
            _check_types(item, inner, sub)
    status = d.get("status")
    if not prefix and status is not None and status not in STATUSES:
        raise RecordError(f"field 'status' must be one of {', '.join(STATUSES)}, got {json.dumps(status)[:60]}")


def _jsonable(obj: Any) -> Any:
    """Plain JSON types. A non-finite float becomes the string ``'nan'``/``'inf'`` (strict JSON
    has no NaN; a diverged number stays visible, and ``float()`` reads it back)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else repr(obj)
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy / torch scalars
        return _jsonable(obj.item())
    return obj


def record_files(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The given files, and every ``*.json`` under the given folders (recursively, sorted, no hidden files)."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files.extend(sorted(q for q in p.rglob("*.json") if not q.name.startswith(".")))
        else:
            files.append(p)
    return files


def load_records(paths: Sequence[str | os.PathLike[str]]) -> list[RunRecord]:
    """Every ``*.json`` run record under the given files or folders (recursively), sorted by path."""
    return [RunRecord.load(f) for f in record_files(paths)]


# -- hashing ----------------------------------------------------------------------------
def config_hash(config: Mapping[str, Any]) -> str:
    """16 hex digits of sha256 over the canonical JSON of ``config`` (sorted keys, no spaces)."""
    text = json.dumps(_jsonable(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# -- provenance -------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def code_version() -> CodeVersion:
    """offshift's version and, inside a git checkout, its commit and whether the tree is dirty.

    An installed wheel is not a checkout: there ``commit`` and ``dirty`` are None and the
    version alone names the code, even when the virtualenv sits inside another repository
    (whose commit would say nothing about offshift's code).
    """
    root = Path(__file__).resolve().parent.parent
    commit: str | None = None
    dirty: bool | None = None
    try:
        top = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--show-toplevel"], capture_output=True, text=True, timeout=10,
            check=True
        )
        if Path(top.stdout.strip()).resolve() != root:
            return CodeVersion(version=__version__, commit=None, dirty=None)
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        )
        commit = out.stdout.strip() or None
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
            timeout=10, check=True
        )
        dirty = bool(status.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return CodeVersion(version=__version__, commit=commit, dirty=dirty)


def package_versions() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine_info(device: str = "cpu") -> dict[str, Any]:
    import torch

    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        # the SIMD kernels torch dispatches to (DEFAULT, AVX2, AVX512, ...): float32 results, and
        # with them whole training runs, are reproducible only between hosts of the same kind
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        # and the processor: the same dispatch level on another vendor's or generation's cores
        # (MKL and oneDNN pick their kernels by CPU) rounds differently again
        **cpu_identity(),
    }
    if str(device).startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def cpu_identity(cpuinfo: str = "/proc/cpuinfo") -> dict[str, str | None]:
    """``cpu_vendor``, ``cpu_family`` and ``cpu_model_name`` of the first processor in
    ``cpuinfo`` (``GenuineIntel``, ``6``, ...); None each where the file is absent or silent."""
    out: dict[str, str | None] = {"cpu_vendor": None, "cpu_family": None, "cpu_model_name": None}
    fields = {"vendor_id": "cpu_vendor", "cpu family": "cpu_family", "model name": "cpu_model_name"}
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                if not line.strip():
                    break  # the end of the first processor's block
                name, _, value = line.partition(":")
                key = fields.get(name.strip())
                if key is not None:
                    out[key] = value.strip() or None
    except OSError:
        pass
    return out


def host_kind(machine: Mapping[str, Any]) -> str:
    """The kind of host a run record's ``machine`` names, as far as it names it: vendor, CPU
    family and SIMD dispatch level (``"AuthenticAMD family 26 AVX512"``); a float32 CPU run
    reproduces bit for bit only on a host of the same kind. Parts a record lacks are left out
    (records before 2026-12-21 carry only the dispatch level, records before 2026-12-17 none)."""
    vendor, family, cap = machine.get("cpu_vendor"), machine.get("cpu_family"), machine.get("cpu_capability")
    parts = [str(vendor) if vendor else None, f"family {family}" if family else None, str(cap) if cap else None]
    return " ".join(p for p in parts if p) or "unrecorded"


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
