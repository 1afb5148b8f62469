"""The one training loop, offline and online.

:class:`Trainer` repeats, for ``steps`` steps::

    [online]  collector.collect(agent, buffer, env_steps_per_step)   # env -> buffer
    for _ in range(updates_per_step):                                 # after update_after
        metrics = agent.update(buffer.sample(batch_size))             # tensors, no sync
    every log_every        -> CSV (+ TensorBoard) of window means     # the only metric sync
    every eval_every       -> evaluate(agent.act) -> learning curve   # raw env returns
    every checkpoint_every -> checkpoint (agent, buffer, collector, trainer state)

and writes one :class:`~offshift.records.RunRecord` per policy. Offline and online differ
only in whether a collector feeds the buffer; :mod:`offshift.offline` and
:mod:`offshift.online` build the two kinds of run and hand them to this loop, which imports
neither (tests/test_layers.py).

Resume is exact: a checkpoint holds every piece of state the remaining steps read
(parameters, optimizer moments, every generator, the metric window, the curve), and
evaluation is stateless (fresh envs reset with recorded seeds), so N steps, a checkpoint
and N more steps give the same parameters and record numbers as 2N uninterrupted steps
(tested). Checkpoints hold tensors and plain containers only and load with
``torch.load(weights_only=True)``; one written under another config is refused
(:class:`CheckpointError`, by config hash).

Failure handling: non-finite metrics (or parameters, at checkpoint time) stop training
without writing a checkpoint -- the last good one stays -- and the records say ``failed``
and why (:class:`TrainingError`). Ctrl-C is caught at the next step boundary: a
checkpoint is written there, the records say ``interrupted``, and KeyboardInterrupt is
re-raised (a second Ctrl-C stops at once, leaving the last periodic checkpoint).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import InitVar, dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import torch

from offshift.algos.base import Agent
from offshift.atomic import OutputError, atomic_path, check_writable, unwritable
from offshift.buffer import Buffer
from offshift.errors import CheckpointError, ConfigError, OffshiftError, TrainingError
from offshift.evaluate import EnvPool, EvalResult, EvalSpec, agent_act_fn
from offshift.records import (
    EvalPoint,
    RunRecord,
    TrainEpisode,
    code_version,
    machine_info,
    now_iso,
    package_versions,
)

CHECKPOINT_FORMAT = 1
_CKPT_RE = re.compile(r"^step_(\d+)\.pt$")


# -- configuration ----------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class TrainerConfig:
    """How long to train and how often to log, evaluate and checkpoint."""

    steps: int
    """Trainer steps. Offline: one gradient update each. Online: env steps, then updates."""
    seed: int = 0
    """Run seed: buffer sampling, agent initialisation and evaluation episodes derive from it."""
    eval_every: int = 5000
    """Evaluate every N steps (and always after the last step); 0 = only after the last."""
    eval_episodes: int = 10
    """Evaluation episodes per policy."""
    checkpoint_every: int = 5000
    """Checkpoint every N steps (and after the last step); 0 = only after the last."""
    log_every: int = 1000
    """Log window means of the update metrics every N steps (the only device->host sync)."""
    keep_checkpoints: int = 2
    """Most recent checkpoints kept on disk."""
    device: str = "cpu"
    env_steps_per_step: int = 1
    """Online only: environment steps the collector takes per trainer step."""
    update_after: int = 0
    """Online only: steps of collection before the first update (warm-up)."""
    updates_per_step: int = 1
    """Gradient updates per trainer step (after ``update_after``)."""
    max_eval_envs: int = 64
    """Evaluation envs per policy (episodes beyond it run one after another)."""
    batch_size: InitVar[int | None] = None
    """Only for a Trainer driven by hand with an agent that has no algorithm config (a test's
    stub). Not a field: a run's batch size is its algorithm config's ``batch_size``, which the
    runners pass to :class:`Trainer` (and record in ``trainer_config``)."""

    def __post_init__(self, batch_size: int | None) -> None:
        if batch_size is not None and (not isinstance(batch_size, int) or isinstance(batch_size, bool)
                                       or batch_size < 1):
            raise ConfigError(f"trainer batch_size must be an integer >= 1, got {batch_size!r}")
        object.__setattr__(self, "_batch_size", batch_size)
        positive = ("steps", "eval_episodes", "log_every", "keep_checkpoints", "max_eval_envs")
        for name in positive:
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ConfigError(f"trainer {name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("eval_every", "checkpoint_every", "update_after", "env_steps_per_step", "updates_per_step"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ConfigError(f"trainer {name} must be an integer >= 0, got {getattr(self, name)!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"trainer seed must be an integer >= 0, got {self.seed!r}")
        if not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise ConfigError(f"device must be 'cpu', 'cuda' or 'cuda:N', got '{self.device}'")

    # Fields that cannot change any number of a run: left out of config hashes, so that a
    # resumed run may log or checkpoint at another rate.
    BOOKKEEPING = ("checkpoint_every", "log_every", "keep_checkpoints")

    def numbers_dict(self, *, batch_size: int) -> dict[str, Any]:
        """The fields that determine the run's numbers (what config hashes cover), with the
        batch size the run samples (its algorithm config's)."""
        d = {**dataclasses.asdict(self), "batch_size": int(batch_size)}
        for k in self.BOOKKEEPING:
            d.pop(k)
        return d

    @property
    def hand_batch_size(self) -> int | None:
        """The ``batch_size`` given to a hand-driven TrainerConfig (None: the runner's)."""
        return self._batch_size  # type: ignore[attr-defined]


def resolve_device(name: str) -> torch.device:
    """``cpu`` or an available CUDA device; :class:`ConfigError` otherwise."""
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {name}: CUDA is not available on this machine (torch {torch.__version__})")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) present")
        return dev
    if name != "cpu":
        raise ConfigError(f"device must be 'cpu', 'cuda' or 'cuda:N', got '{name}'")
    return torch.device("cpu")


def derive_seed(seed: int, stream: int) -> int:
    """An independent 63-bit seed for one use (``stream``) of the run seed."""
    state = np.random.SeedSequence([int(seed), int(stream)]).generate_state(2, dtype=np.uint32)
    return int(state.view(np.uint64)[0] >> 1)


BUFFER_SEED_STREAM = 1


def check_warmup(what: str, warmup: int, budget: int, *, unit: str = "updates") -> None:
    """Refuse a run whose budget of ``budget`` updates ends inside (or at the end of) a warm-up
    of ``warmup`` updates: nothing after the warm-up would be trained, so every shift of a sweep
    would give the same result. ``what`` names the field, e.g. ``cql.policy_eval_start``;
    ``unit`` what both count (online runs: ``env steps``)."""
    if warmup > 0 and budget <= warmup:
        raise ConfigError(
            f"{what}={warmup:,}: the run's budget of {budget:,} {unit} (--steps) ends inside this warm-up, "
            f"so nothing after it is trained; raise --steps above {warmup:,} or shorten the warm-up "
            f"(--set {what.rsplit('.', 1)[-1]}=N)"
        )


# -- online collection ------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class EpisodeStats:
    """A training episode a collector finished: raw task return (no shift, no bonus)."""

    episode_return: float
    length: int
    policy: int | None = None
    """Policy that acted (None: the process's only behaviour policy)."""


AgentT_contra = TypeVar("AgentT_contra", bound=Agent, contravariant=True)
"""The agents a collector can drive (online.Collector: an OnlineAgent)."""


@runtime_checkable
class Collector(Protocol[AgentT_contra]):
    """Steps environments with the agent and appends transitions to the buffer (online training).

    ``collect`` runs ``steps`` environment steps (per env) with ``agent.act(obs,
    explore=True)`` (or random actions during its own warm-up), adds each transition to
    ``buffer`` with its reward columns already relabeled, and returns the episodes that
    finished. ``state_dict`` must hold tensors and plain containers only (it is loaded
    with ``weights_only=True``) and everything needed to continue bit-exactly: env
    state, the current episode's partial return, generators.
    """

    def collect(self, agent: AgentT_contra, buffer: Buffer, steps: int) -> list[EpisodeStats]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


# -- logs -------------------------------------------------------------------------------
class CsvLog:
    """A CSV file of rows keyed by ``step``; on resume, rows after the resumed step are dropped."""

    def __init__(self, path: Path, *, keep_until: int | None) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = []
        self.header: list[str] = []
        if keep_until is not None and path.exists():
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                self.header = list(reader.fieldnames or [])
                self.rows = [r for r in reader if r.get("step") and int(r["step"]) <= keep_until]
        self._rewrite()

    def _rewrite(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path, overwrite=True) as tmp, tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.header)
            if self.header:
                w.writeheader()
            w.writerows(self.rows)

    def write(self, row: Mapping[str, Any]) -> None:
        row = {k: _fmt(v) for k, v in row.items()}
        self.rows.append(row)
        if not self.header or any(k not in self.header for k in row):
            self.header += [k for k in row if k not in self.header]
            self._rewrite()
            return
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.header).writerow(row)


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v)
    return "" if v is None else v


def _tensorboard(out_dir: Path, purge_step: int | None) -> Any:
    """A SummaryWriter when TensorBoard is installed, else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out_dir / "tensorboard"), purge_step=purge_step)


# -- checkpoints ------------------------------------------------------------------------
def checkpoint_dir(out_dir: str | os.PathLike[str]) -> Path:
    return Path(out_dir) / "checkpoints"


def list_checkpoints(out_dir: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """``(step, path)`` of every checkpoint in ``out_dir``, oldest first."""
    d = checkpoint_dir(out_dir)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT_RE.match(p.name))]
    return sorted(found)


def extendable_key(config: Mapping[str, Any]) -> str:
    """The checkpoint key: the config hash without the trainer's step budget.

    Nothing in a run depends on its total number of steps (no schedule is relative to
    the end), so ``--resume`` with a larger ``--steps`` continues a finished run exactly as
    a longer run would have gone -- except that the old end, if it is not a multiple of
    ``eval_every``, leaves one extra evaluation point in the curve.
    """
    from offshift.records import config_hash

    trainer = {k: v for k, v in dict(config["trainer"]).items() if k != "steps"}
    return config_hash({**config, "trainer": trainer})


class DamagedCheckpoint(CheckpointError):
    """A checkpoint file that cannot be read back (truncated, overwritten, not a checkpoint)."""


def load_checkpoint(path: Path, *, key: str, device: torch.device) -> dict[str, Any]:
    """Load with ``weights_only=True``; refuse a checkpoint written under another config.

    A file that holds Python objects other than tensors and plain containers is refused,
    never unpickled; a file that cannot be read back raises :class:`DamagedCheckpoint`.
    """
    import pickle

    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        unsafe = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if unsafe:  # torch's message advises weights_only=False: arbitrary code execution; not ours to give
            raise CheckpointError(
                f"{path}: refused: the file holds a Python object ({unsafe.group(1)}), not only tensors and plain "
                "containers; offshift never unpickles a checkpoint, and its own checkpoints never need it"
            ) from None
        raise DamagedCheckpoint(
            f"{path}: not a loadable checkpoint ({type(exc).__name__}: {_last_line(exc)})"
        ) from None
    except (OSError, MemoryError) as exc:
        # The file may be fine: the disk, the permissions or the memory failed. Never set such a
        # checkpoint aside as damaged (a later resume would then start over).
        raise CheckpointError(f"{path}: cannot read the checkpoint now ({type(exc).__name__}: {_first_line(exc)}); "
                              "it is left as it is: fix the cause and --resume again") from None
    except Exception as exc:  # noqa: BLE001 - a truncated zip, EOF, a bad magic number: many types
        if isinstance(exc, RuntimeError) and "out of memory" in str(exc).lower():  # CUDA OOM
            raise CheckpointError(f"{path}: out of memory while loading the checkpoint; it is left as it is") from None
        raise DamagedCheckpoint(
            f"{path}: not a loadable checkpoint ({type(exc).__name__}: {_first_line(exc)})"
        ) from None
    if not isinstance(state, dict) or "format" not in state:
        raise DamagedCheckpoint(f"{path}: not an offshift checkpoint (no format field)")
    if state["format"] != CHECKPOINT_FORMAT:  # written by another offshift version: readable, not ours to discard
        raise CheckpointError(
            f"{path}: checkpoint format {state['format']!r}, this offshift reads {CHECKPOINT_FORMAT}; "
            "resume it with the offshift version that wrote it"
        )
    if state.get("key") != key:
        raise CheckpointError(
            f"{path}: checkpoint belongs to another configuration (config hash {state.get('key')}, "
            f"this run is {key}); use another --out or the original settings"
        )
    return state


def _first_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split("\n")[0].split())
    return text[:200] or type(exc).__name__


def _last_line(exc: BaseException) -> str:
    """torch's weights-only errors put advice first and the reason last."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    reason = next((ln for ln in reversed(lines) if "error" in ln.lower() or "unsupported" in ln.lower()), "")
    return (reason or (lines[0] if lines else type(exc).__name__))[:200]


def nonfinite_tensors(state: Any, prefix: str = "") -> list[str]:
    """Names of floating tensors in a nested state that hold NaN or inf."""
    out: list[str] = []
    if isinstance(state, torch.Tensor):
        if state.is_floating_point() and not bool(torch.isfinite(state).all()):
            out.append(prefix or "<tensor>")
    elif isinstance(state, Mapping):
        for k, v in state.items():
            out += nonfinite_tensors(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(state, (list, tuple)):
        for i, v in enumerate(state):
            out += nonfinite_tensors(v, f"{prefix}[{i}]")
    return out


def _point_to_state(p: EvalPoint) -> dict[str, Any]:
    return dataclasses.asdict(p) | {"returns": list(p.returns), "lengths": list(p.lengths)}


def _point_from_state(d: Mapping[str, Any]) -> EvalPoint:
    return EvalPoint(
        step=int(d["step"]),
        mean_return=float(d["mean_return"]),
        std_return=float(d["std_return"]),
        normalized_score=None if d["normalized_score"] is None else float(d["normalized_score"]),
        returns=tuple(float(x) for x in d["returns"]),
        lengths=tuple(int(x) for x in d["lengths"]),
    )


class _Interrupt:
    """SIGINT -> a flag checked at step boundaries; a second SIGINT raises at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None
        self._installed = False

    def __enter__(self) -> _Interrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc: Any) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)


class _NonFinite(Exception):
    def __init__(self, names: Sequence[str], where: str) -> None:
        super().__init__(f"non-finite {where} {', '.join(names)}")
        self.names, self.where = list(names), where


# -- the loop ---------------------------------------------------------------------------
class Trainer:
    """The one loop. ``records`` are templates (one per policy) that the Trainer completes.

    ``checkpoint_key`` is the hash of the whole process config: a checkpoint carrying
    another key is refused on resume. ``eval_spec`` gives the env and references; its
    episodes, seed and sub-env count are taken from ``config``. ``batch_size``: the rows of
    every update, the algorithm config's (the runners pass ``algo_config.batch_size``).
    """

    def __init__(
        self,
        agent: Agent,
        buffer: Buffer,
        config: TrainerConfig,
        *,
        eval_spec: EvalSpec,
        records: Sequence[RunRecord],
        out_dir: str | os.PathLike[str],
        checkpoint_key: str,
        collector: Collector[Any] | None = None,
        progress: bool | None = None,
        on_step: Callable[[int], None] | None = None,
        batch_size: int | None = None,
    ) -> None:
        if len(records) != agent.num_policies:
            raise ValueError(f"need one record template per policy: {len(records)} != {agent.num_policies}")
        self.agent = agent
        self.buffer = buffer
        self.config = config
        self.batch_size = _one_batch_size(batch_size, config.hand_batch_size)
        self.device = resolve_device(config.device)
        self.eval_spec = dataclasses.replace(
            eval_spec, episodes=config.eval_episodes, seed=config.seed, max_envs=config.max_eval_envs
        )
        self.env_pool = EnvPool()  # the evaluation envs, made at the first evaluation, kept to the end
        self.templates = list(records)
        self.out_dir = Path(out_dir)
        self.key = checkpoint_key
        self.collector = collector
        self.progress = progress
        self.on_step = on_step  # test hook, called after each step's updates
        P = agent.num_policies
        self.step = 0
        self.updates = 0
        self.env_steps = 0
        self.curves: list[list[EvalPoint]] = [[] for _ in range(P)]
        self.train_episodes: list[tuple[int, EpisodeStats]] = []
        self.metric_sums: dict[str, torch.Tensor] = {}
        self.metric_count = 0
        self.train_time = 0.0
        self.wall_time = 0.0
        self.last_checkpoint_step: int | None = None
        self.last_checked_step = 0
        self._segment_start = time.perf_counter()

    # -- public -------------------------------------------------------------------------
    def run(self, *, resume: bool = False) -> list[RunRecord]:
        """Train to ``config.steps`` (from the latest checkpoint with ``resume``); return the records."""
        cfg = self.config
        check_writable(self.out_dir, "run folder (--out)")  # read-only or full: one line before any file
        existing = list_checkpoints(self.out_dir)
        set_aside = sorted(checkpoint_dir(self.out_dir).glob("*.damaged")) if resume else []
        if resume and set_aside and not existing:
            # every checkpoint was set aside earlier: a fresh start would empty the logs of the run
            raise CheckpointError(
                f"{checkpoint_dir(self.out_dir)}: no usable checkpoint, only {len(set_aside)} set aside as *.damaged "
                f"({set_aside[-1].name}, ...); inspect them, then delete them (or choose another --out) to start afresh"
            )
        if existing and not resume:
            raise ConfigError(
                f"{self.out_dir} already holds a run (checkpoints up to step {existing[-1][0]}); "
                "pass --resume to continue it or choose another --out"
            )
        if resume and existing:
            self._restore_latest(existing)
        t_session = time.perf_counter()
        wall_at_start = self.wall_time
        keep = self.step if resume else None  # a fresh run starts its logs afresh
        self.log = CsvLog(self.out_dir / "log.csv", keep_until=keep)
        self.eval_log = CsvLog(self.out_dir / "eval.csv", keep_until=keep)
        self.episode_log = (
            CsvLog(self.out_dir / "episodes.csv", keep_until=keep) if self.collector is not None else None
        )
        self.tb = _tensorboard(self.out_dir, purge_step=self.step + 1 if resume and self.step else None)
        self._write_records("running", None)

        from tqdm.auto import tqdm

        pbar = tqdm(
            total=cfg.steps,
            initial=self.step,
            unit="step",
            dynamic_ncols=True,
            disable=(not self.progress) if self.progress is not None else None,
            desc=self.templates[0].algorithm,
        )
        status, error = "completed", None
        interrupt = _Interrupt()
        try:
            with interrupt:
                seg = self._segment_start = time.perf_counter()
                while self.step < cfg.steps:
                    if interrupt.requested:
                        raise KeyboardInterrupt
                    self._one_step()
                    self.step += 1
                    pbar.update(1)
                    if self.on_step is not None:
                        self.on_step(self.step)
                    due_log = self.step % cfg.log_every == 0 or self.step == cfg.steps
                    due_eval = (cfg.eval_every and self.step % cfg.eval_every == 0) or self.step == cfg.steps
                    due_ckpt = ((cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0)
                                or self.step == cfg.steps)
                    if due_log or due_eval or due_ckpt:
                        self._sync()
                        self.train_time += time.perf_counter() - seg
                        self.wall_time = wall_at_start + time.perf_counter() - t_session
                        if due_log:
                            self._log()
                        if due_eval:
                            self._check_metrics()
                            self._evaluate(pbar)
                        if due_ckpt:
                            self._save_checkpoint()
                        seg = self._segment_start = time.perf_counter()
                # a Ctrl-C during the last step's bookkeeping: the run is complete anyway
        except KeyboardInterrupt:
            status = "interrupted"
            error = f"interrupted by the user at step {self.step}"
            if interrupt.requested and self.last_checkpoint_step != self.step:
                self.train_time += time.perf_counter() - self._segment_start  # the step boundary is clean
                self.wall_time = wall_at_start + time.perf_counter() - t_session
                try:
                    self._save_checkpoint()
                except _NonFinite as nf:
                    status, error = "failed", self._nonfinite_message(nf)
            self.wall_time = wall_at_start + time.perf_counter() - t_session
            pbar.close()
            self._write_records(status, error)
            self._close()
            raise
        except _NonFinite as nf:
            self.wall_time = wall_at_start + time.perf_counter() - t_session
            pbar.close()
            message = self._nonfinite_message(nf)
            self._write_records("failed", message)
            self._close()
            raise TrainingError(message) from None
        except BaseException as exc:
            self.wall_time = wall_at_start + time.perf_counter() - t_session
            pbar.close()
            full = unwritable(exc)
            if full is None:
                self._write_records("failed", f"{type(exc).__name__}: {exc}")
                self._close()
                raise
            # The folder cannot take output (full, read-only): the run did not fail, its disk did. The
            # last checkpoint and records stay as they were; --resume continues once there is room.
            try:
                self._close()
            except OSError:
                pass
            for log in ("log.csv", "eval.csv", "episodes.csv"):
                p = self.out_dir / log
                if p.is_file() and p.stat().st_size == 0:
                    p.unlink(missing_ok=True)
            last = self.last_checkpoint_step
            raise OutputError(
                f"{full.filename or self.out_dir}: cannot write ({full.strerror or full}) at step {self.step}; "
                + (f"the checkpoint of step {last} is kept: " if last is not None else "")
                + "free space (or make the folder writable) and rerun with --resume"
            ) from exc
        pbar.close()
        self.wall_time = wall_at_start + time.perf_counter() - t_session
        records = self._write_records(status, error)
        self._close()
        return records

    # -- one step -----------------------------------------------------------------------
    def _one_step(self) -> None:
        cfg = self.config
        if self.collector is not None and cfg.env_steps_per_step:
            finished = self.collector.collect(self.agent, self.buffer, cfg.env_steps_per_step)
            self.env_steps += cfg.env_steps_per_step
            for ep in finished:
                self.train_episodes.append((self.step + 1, ep))
                assert self.episode_log is not None
                self.episode_log.write(
                    {"step": self.step + 1, "policy": ep.policy, "return": ep.episode_return, "length": ep.length}
                )
        if self.step >= cfg.update_after:
            for _ in range(cfg.updates_per_step):
                metrics = self.agent.update(self.buffer.sample(self.batch_size))
                self._accumulate(metrics)
                self.updates += 1

    @torch.no_grad()  # a metric that still requires grad must not chain the sums into its graph
    def _accumulate(self, metrics: Mapping[str, torch.Tensor]) -> None:
        sums = self.metric_sums
        for name, value in metrics.items():
            if name in sums:
                sums[name].add_(value)  # float64 += float32: promoted in place, on the device, no sync
            else:
                v = value if isinstance(value, torch.Tensor) else torch.as_tensor(float(value))
                sums[name] = v.detach().to(device=self.device, dtype=torch.float64).clone()
        self.metric_count += 1

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    # -- bookkeeping --------------------------------------------------------------------
    def _check_metrics(self) -> None:
        """One host sync: are all metrics of the current window finite?"""
        if not self.metric_sums:
            self.last_checked_step = self.step
            return
        flags = torch.stack([torch.isfinite(v).all() for v in self.metric_sums.values()])
        if not bool(flags.all()):
            bad = [k for k, ok in zip(self.metric_sums, flags.tolist()) if not ok]
            raise _NonFinite(bad, "training metric(s)")
        self.last_checked_step = self.step

    def _nonfinite_message(self, nf: _NonFinite) -> str:
        last = self.last_checkpoint_step
        keep = f"last good checkpoint: step {last}" if last is not None else "no checkpoint was written"
        return (
            f"{nf} between steps {self.last_checked_step} and {self.step}; training stopped ({keep}). "
            "Lower the learning rate or the shift/scale, or check the dataset's rewards"
        )

    def _log(self) -> None:
        self._check_metrics()
        row: dict[str, Any] = {"step": self.step, "updates": self.updates, "env_steps": self.env_steps}
        row["wall_time_s"] = round(self.wall_time, 3)
        row["updates_per_s"] = self.updates / self.train_time if self.train_time > 0 else None
        if self.metric_count:
            means = {k: (v / self.metric_count) for k, v in self.metric_sums.items()}
            for k, v in means.items():
                flat = v.reshape(-1).tolist()
                if len(flat) == 1:
                    row[k] = flat[0]
                else:
                    row[f"{k}/mean"] = float(np.mean(flat))
                    row.update({f"{k}/m{i}": x for i, x in enumerate(flat)})
        self.log.write(row)
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(f"train/{k}", v, self.step)
        self.metric_sums = {}
        self.metric_count = 0

    def _evaluate(self, pbar: Any) -> EvalResult:
        # An evaluation calls act() until the longest episode of *any* policy ends, so the act
        # noise it draws (BCQ's candidates) depends on every member's episode lengths. Carried
        # over, that would make member m's later scores depend on the other members: every
        # evaluation starts from the act-noise state training left, and leaves it there.
        gen = getattr(self.agent, "act_generator", None)
        if not isinstance(gen, torch.Generator):
            gen = None
        saved = None if gen is None else gen.get_state()
        try:
            result = self.eval_spec.run(agent_act_fn(self.agent), num_policies=self.agent.num_policies,
                                        device=self.device, pool=self.env_pool)
        finally:
            if gen is not None and saved is not None:
                gen.set_state(saved)
        for p, curve in enumerate(self.curves):
            point = EvalPoint(
                step=self.step,
                mean_return=result.mean_returns[p],
                std_return=result.std_returns[p],
                normalized_score=result.normalized_scores[p],
                returns=result.returns[p],
                lengths=result.lengths[p],
            )
            curve.append(point)
            self.eval_log.write(
                {
                    "step": self.step,
                    "policy": p,
                    "mean_return": point.mean_return,
                    "std_return": point.std_return,
                    "normalized_score": point.normalized_score,
                }
            )
            if self.tb is not None:
                self.tb.add_scalar(f"eval/return/p{p}", point.mean_return, self.step)
                if point.normalized_score is not None:
                    self.tb.add_scalar(f"eval/normalized_score/p{p}", point.normalized_score, self.step)
        scores = [s for s in result.normalized_scores if s is not None]
        if scores:
            pbar.set_postfix_str(f"score {' '.join(f'{s:.1f}' for s in scores)}", refresh=False)
        else:
            pbar.set_postfix_str(f"return {' '.join(f'{r:.1f}' for r in result.mean_returns)}", refresh=False)
        self._write_records("running", None)
        return result

    # -- checkpoints --------------------------------------------------------------------
    def _trainer_state(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "updates": self.updates,
            "env_steps": self.env_steps,
            "curves": [[_point_to_state(p) for p in c] for c in self.curves],
            "train_episodes": [
                [s, e.episode_return, e.length, -1 if e.policy is None else e.policy] for s, e in self.train_episodes
            ],
            "metric_sums": dict(self.metric_sums),
            "metric_count": self.metric_count,
            "train_time": self.train_time,
            "wall_time": self.wall_time,
            "last_checked_step": self.last_checked_step,
        }

    def _save_checkpoint(self) -> Path:
        self._check_metrics()
        agent_state = self.agent.state_dict()
        bad = nonfinite_tensors(agent_state)
        if bad:
            raise _NonFinite(bad[:5], "agent state")
        state = {
            "format": CHECKPOINT_FORMAT,
            "key": self.key,
            "group_key": self.templates[0].group_key,  # the records' key (the checkpoint's leaves out --steps)
            "step": self.step,
            "agent": agent_state,
            "buffer": self.buffer.state_dict(include_data=self.collector is not None),
            "collector": None if self.collector is None else self.collector.state_dict(),
            "trainer": self._trainer_state(),
        }
        path = checkpoint_dir(self.out_dir) / f"step_{self.step:09d}.pt"
        # Serialized in memory, then written with plain file I/O: torch's own file writer turns
        # a full disk into an opaque RuntimeError, this way it stays an OSError (ENOSPC) that a
        # sweep recognises and stops on.
        blob = io.BytesIO()
        torch.save(state, blob)
        with atomic_path(path, overwrite=True) as tmp, open(tmp, "wb") as f:
            f.write(blob.getbuffer())
        del blob
        self.last_checkpoint_step = self.step
        for _, old in list_checkpoints(self.out_dir)[: -self.config.keep_checkpoints]:
            old.unlink(missing_ok=True)
        return path

    def _restore_latest(self, existing: Sequence[tuple[int, Path]]) -> None:
        """Restore the newest checkpoint that reads back; a damaged newer one is set aside (renamed
        ``*.damaged``) and the fallback is said on stderr, so that nothing is lost silently."""
        import sys

        damaged: list[str] = []
        for _, path in reversed(existing):
            try:
                self._restore(path)
            except DamagedCheckpoint as exc:
                damaged.append(str(exc))
                path.replace(path.with_name(path.name + ".damaged"))
                continue
            for message in damaged:
                print(f"offshift: {message}; set aside as *.damaged", file=sys.stderr)
            if damaged:
                print(f"offshift: resuming from the previous checkpoint, {path} (step {self.step})", file=sys.stderr)
            return
        raise CheckpointError(
            f"{checkpoint_dir(self.out_dir)}: no checkpoint reads back ({'; '.join(damaged)}); "
            "they are kept as *.damaged: choose another --out to start afresh"
        )

    def _restore(self, path: Path) -> None:
        state = load_checkpoint(path, key=self.key, device=self.device)
        try:
            self.agent.load_state_dict(state["agent"])
            self.buffer.load_state_dict(state["buffer"])
            if self.collector is not None:
                if state["collector"] is None:
                    raise CheckpointError(f"{path}: checkpoint has no collector state (an offline run?)")
                self.collector.load_state_dict(state["collector"])
            t = state["trainer"]
            self.step = int(t["step"])
            self.updates = int(t["updates"])
            self.env_steps = int(t["env_steps"])
            self.curves = [[_point_from_state(p) for p in c] for c in t["curves"]]
            self.train_episodes = [
                (int(s), EpisodeStats(episode_return=float(r), length=int(n), policy=None if p < 0 else int(p)))
                for s, r, n, p in t["train_episodes"]
            ]
            self.metric_sums = {k: v.to(self.device) for k, v in t["metric_sums"].items()}
            self.metric_count = int(t["metric_count"])
            self.train_time = float(t["train_time"])
            self.wall_time = float(t["wall_time"])
            self.last_checked_step = int(t["last_checked_step"])
        except OffshiftError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: checkpoint does not fit this run ({type(exc).__name__}: {exc})") from None
        if self.step > self.config.steps:
            raise CheckpointError(
                f"{path}: checkpoint is at step {self.step}, past this run's --steps {self.config.steps}; "
                "resume with at least that many steps"
            )
        if len(self.curves) != self.agent.num_policies:
            raise CheckpointError(
                f"{path}: checkpoint has {len(self.curves)} policies, this run {self.agent.num_policies}"
            )
        self.last_checkpoint_step = self.step

    # -- records ------------------------------------------------------------------------
    def _write_records(self, status: str, error: str | None) -> list[RunRecord]:
        out: list[RunRecord] = []
        code, packages = code_version(), package_versions()
        machine = machine_info(str(self.device))
        ups = self.updates / self.train_time if self.train_time > 0 and self.updates else None
        for p, template in enumerate(self.templates):
            curve = tuple(self.curves[p])
            best = max(curve, key=lambda pt: pt.mean_return) if curve else None
            final = curve[-1] if status == "completed" and curve and curve[-1].step == self.step else None
            episodes = tuple(
                TrainEpisode(step=s, episode_return=e.episode_return, length=e.length)
                for s, e in self.train_episodes
                if e.policy is None or e.policy == p
            )
            rec = dataclasses.replace(
                template,
                trainer_config={**dataclasses.asdict(self.config), "batch_size": self.batch_size},
                device=str(self.device),
                references=None if self.eval_spec.references is None else self.eval_spec.references.to_dict(),
                eval_env=self.eval_spec.env if isinstance(self.eval_spec.env, str) else template.env_id,
                eval_seeds=_eval_seeds(self.eval_spec),
                curve=curve,
                final=final,
                best=best,
                train_episodes=episodes,
                status=status,
                error=error,
                steps_done=self.step,
                env_steps=self.env_steps,
                wall_time_s=self.wall_time,
                updates_per_s=ups,
                code=code,
                packages=packages,
                machine=machine,
                created=now_iso(),
            )
            rec.save(record_path(self.out_dir, rec))
            out.append(rec)
        return out

    def _close(self) -> None:
        """Release what the run holds: the kept evaluation envs and the TensorBoard writer."""
        self.env_pool.close()
        if self.tb is not None:
            self.tb.close()


def _one_batch_size(given: int | None, hand: int | None) -> int:
    """The Trainer's batch size: the runner's (the algorithm config's), else a hand-driven config's."""
    if given is not None and (not isinstance(given, int) or isinstance(given, bool) or given < 1):
        raise ConfigError(f"batch_size must be an integer >= 1, got {given!r}")
    if given is not None and hand is not None and given != hand:
        raise ConfigError(f"TrainerConfig batch_size {hand} disagrees with the algorithm's batch_size {given}; "
                          "the batch size is the algorithm config's (--batch-size, or batch_size in the overrides)")
    if given is None and hand is None:
        raise ConfigError("the Trainer needs a batch size: pass the algorithm config's batch_size")
    return int(given if given is not None else hand)  # type: ignore[arg-type]


def _eval_seeds(spec: EvalSpec) -> tuple[int, ...]:
    from offshift.evaluate import episode_seeds

    return episode_seeds(spec.seed, spec.episodes)


def record_path(out_dir: str | os.PathLike[str], record: RunRecord) -> Path:
    """``OUT/records/<policy>_<shift tag>.json``: one file per policy of the process."""
    from offshift.relabel import format_shift

    tag = "policy" if record.shift is None else format_shift(record.shift, record.scale)
    return Path(out_dir) / "records" / f"{record.policy_index:02d}_{tag}.json"
