"""A replay card's data: the replay buffer of an ``offshift online`` run up to one of its checkpoints.

Read from the run's replay recording (``offshift online --record-replay``: ``RUN/replay/``,
format :mod:`offshift.data.replay_log`) when it has one that covers the checkpoint: raw
transitions, rewards, terminations, truncations and reset seeds as the run recorded them,
with no torch and nothing of the trainer's. The card's ``run_checkpoint`` then only names
the step (``step_N.pt``: N trainer steps).

Runs without a recording (older runs, the shipped medium-replay cards among them) are read
by the fallback, :func:`replay_from_checkpoint`: the checkpoint the Trainer writes (its
format tag, the buffer's and the collector's state, the episode log) and the run record next
to it (env, seed, reward shifts, undone). Both give the same dataset for the same run and
step (a test holds them to it, transition for transition).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from offshift import __version__
from offshift.collect.common import SELECT, EpisodeLists, card_meta, part_rng, versions
from offshift.data._minari_compat import serialize_space
from offshift.data.cards import DatasetCard
from offshift.data.minari_layout import flatten_episodes
from offshift.data.replay_log import FORMAT as RECORDING_FORMAT
from offshift.data.replay_log import ReplayLog, has_recording, read_manifest, read_steps
from offshift.data.transitions import Transitions
from offshift.errors import CheckpointError, DatasetError

_CHECKPOINT_NAME = re.compile(r"step_(\d+)\.pt")


def replay_transitions(card: DatasetCard, *, checkpoint: str | os.PathLike[str] | None = None) -> Transitions:
    """The replay buffer of an ``offshift online`` run up to ``checkpoint`` (default: the card's).

    From the run's recording (``RUN/replay/`` beside ``RUN/checkpoints/``) when there is one that
    covers the checkpoint's step, else from the checkpoint itself (:func:`replay_from_checkpoint`,
    the fallback for runs made without ``--record-replay``). A damaged recording is a
    :class:`DatasetError` naming the file and field, never a silent fallback.
    """
    path = Path(checkpoint).expanduser() if checkpoint is not None else card.checkpoint_path
    assert path is not None
    folder = path.parent.parent / "replay"
    named = _CHECKPOINT_NAME.fullmatch(path.name)
    if named is not None and has_recording(folder):
        log = read_manifest(folder)
        env_steps = int(named.group(1)) * log.env_steps_per_step
        if env_steps <= log.steps:
            return replay_from_recording(card, log, env_steps, checkpoint=path)
    return replay_from_checkpoint(card, checkpoint=path)


def replay_from_recording(card: DatasetCard, log: ReplayLog, env_steps: int, *, checkpoint: Path) -> Transitions:
    """The first ``env_steps`` recorded steps of a run, as the run's buffer held them at that step.

    The buffer is a ring of ``buffer_size`` rows: once ``env_steps`` exceeds it, the episodes
    that started before step ``env_steps - buffer_size`` are dropped (partly overwritten), as
    the checkpoint path drops them. Rewards are the recorded raw rewards (float32); an episode
    ends terminated as recorded, else truncated -- a time limit, the run's step, or the
    card's cut. Checked, or :class:`DatasetError`: episodes are contiguous and end exactly
    where the next starts, and ``next_obs[t] == obs[t+1]`` inside each.
    """
    where = str(card.path or card.name)
    manifest = log.folder / "manifest.json"
    if log.env_id != card.env_id:
        raise DatasetError(f"{where}: field 'env_id' is {card.env_id} but the run recorded in {manifest} trained on "
                           f"{log.env_id}")
    data = read_steps(log, env_steps)
    T = env_steps
    starts = data["episode_start"]
    if starts.size == 0 or starts[0] != 0 or np.any(np.diff(starts) <= 0) or \
            not np.array_equal(data["episode_index"], np.arange(starts.size)):
        raise DatasetError(f"{manifest}: fields 'episode_index'/'episode_start' of its parts are not one episode "
                           "after another from step 0")
    done = data["terminations"] | data["truncations"]
    ends = np.r_[starts[1:], T]
    all_lengths = ends - starts
    finished = done[ends - 1]
    if not finished[:-1].all() or int(done.sum()) != int(finished.sum()):
        raise DatasetError(f"{manifest}: episode ends (terminations/truncations) disagree with its episode starts")
    offset = max(0, T - log.buffer_size)  # env step of the oldest row the ring still held
    keep = starts >= offset
    dropped = int(np.sum(~keep & (ends > offset)))
    chosen, cut_ep, excess, want = _select(card, where, all_lengths, keep, f"the recording in {log.folder}")

    eps = EpisodeLists()
    for e in chosen:
        e = int(e)
        n = int(all_lengths[e]) - (excess if e == cut_ep else 0)
        rows = starts[e] + np.arange(n)
        o, o2, te = data["observations"][rows], data["next_observations"][rows], data["terminations"][rows]
        if not np.array_equal(o2[:-1], o[1:]):
            raise DatasetError(f"{manifest}: episode {e} is misaligned in the recording (next_obs[t] != obs[t+1])")
        tr = np.zeros(n, dtype=bool)
        tr[-1] = not te[-1]  # ended without terminating: a time limit, the run's step, or our cut
        eps.add(np.concatenate([o, o2[-1:]]), data["actions"][rows], data["rewards"][rows].astype(np.float32),
                te.copy(), tr, {"seed": int(data["episode_seed"][e]), "run_episode": e})

    step = {
        "op": "replay",
        "card": card.name,
        "env_id": card.env_id,
        "checkpoint": str(checkpoint),
        "recording": str(log.folder),
        "recording_format": RECORDING_FORMAT,
        "checkpoint_step": env_steps // log.env_steps_per_step,
        "run_algorithm": log.algorithm,
        "run_seed": log.seed,
        "run_env_kwargs": dict(log.env_kwargs),
        "run_env_steps": env_steps,
        "rewards_exact": True,
        **_card_provenance(card, want, dropped),
    }
    return _assemble(card, where, eps, data["observations"].shape[1:], step, log.algorithm, log.seed, env_steps,
                     "the recording's")


def replay_from_checkpoint(card: DatasetCard, *, checkpoint: str | os.PathLike[str] | None = None) -> Transitions:
    """The replay buffer of an ``offshift online`` run, read from one of its checkpoints.

    The fallback for runs without a replay recording (made before ``--record-replay``, or
    without it; the shipped medium-replay cards were made this way): it reads the trainer's
    checkpoint internals and undoes the run's reward shifts.

    What the checkpoint holds (:meth:`offshift.buffer.Buffer.state_dict`,
    :meth:`offshift.online.Collector.state_dict`, the Trainer's state): the buffer rows
    ``(s, a, [k*r + b_m]_m, s', terminated)`` in insertion order (a ring: once it wrapped,
    the oldest row is at ``pos``), the collector's step/episode counters and the actions of
    its unfinished episode, and the Trainer's log of every finished training episode
    ``[step, raw return, length, policy]``. The buffer stores no truncations and no episode
    boundaries, but the episode log's lengths give them exactly: episode ``e`` covers env
    steps ``[sum(len[:e]), sum(len[:e+1]))``, and the unfinished episode the rest.
    ``next_obs[t] != obs[t+1]`` alone would also find them in practice (a reset seldom
    reproduces the last observation), but not provably, so it is only a check here.

    Each episode keeps its stored ``terminated`` flags; one that ended without terminating
    was truncated (a time limit), and the unfinished last episode -- or an episode cut by
    ``transitions`` -- ends truncated too (its next observation is real). Raw rewards are
    recovered from a reward column using the run record's shifts (``RUN/records/*.json``):
    exactly (bit for bit) from a column with ``k = 1, b = 0``, else as ``(col - b) / k`` in
    float64, which is within float32 rounding of the raw reward. Episode reset seeds follow
    the collector's rule (a function of the run seed and the episode index) and are recorded
    per episode. If the ring wrapped, the leading, partly overwritten episode is dropped.

    Checked, or :class:`DatasetError`: the episode log matches the step counters, every
    ``next_obs[t] == obs[t+1]`` inside an episode, terminations occur only at episode ends,
    and each finished episode's recovered return matches the logged one.
    """
    import json

    import torch

    from offshift.online import _RESET_STREAM
    from offshift.trainer import CHECKPOINT_FORMAT

    where = str(card.path or card.name)
    path = Path(checkpoint).expanduser() if checkpoint is not None else card.checkpoint_path
    assert path is not None
    if not path.is_file():
        ship = card.shipped_path
        alt = (f"; or load the shipped {card.shipped} by name (offshift datasets info {card.name})"
               if ship is not None and ship.is_file() else "")
        raise DatasetError(
            f"{where}: run checkpoint {path} not found; it is written by the card's train_command: "
            f"`{card.train_command}`{alt}"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - unpickling errors have many types
        raise CheckpointError(f"{path}: not a loadable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an offshift checkpoint (format {CHECKPOINT_FORMAT})")
    buf, col, trainer = state.get("buffer"), state.get("collector"), state.get("trainer")
    if (not isinstance(col, dict) or not isinstance(trainer, dict) or not isinstance(buf, dict)
            or not isinstance(buf.get("data"), dict)):
        raise CheckpointError(f"{path}: no replay buffer with data, or no collector or trainer state "
                              "(not an `offshift online` run)")

    # -- the run's record: env, seed and the reward relabel to undo ---------------------------
    run_dir = path.parent.parent
    record = None
    for rp in sorted((run_dir / "records").glob("*.json")):
        try:
            r = json.loads(rp.read_text())
        except (OSError, ValueError):
            continue
        # checkpoints name their records' group key; older ones only had the (then equal) key
        if r.get("group_key") in (state.get("group_key", state.get("key")), state.get("key")):
            record = r
            break
    if record is None:
        raise DatasetError(f"{path}: no run record of this checkpoint in {run_dir / 'records'} "
                           "(it holds the run's reward shifts, needed to recover the raw rewards)")
    if record.get("env_id") != card.env_id:
        raise DatasetError(f"{where}: field 'env_id' is {card.env_id} but the run at {path} trained on "
                           f"{record.get('env_id')}")
    shifts = [float(b) for b in record.get("shifts") or ()]
    scale, mode = float(record.get("scale", 1.0)), record.get("terminal_mode", "plain")
    if mode != "plain":
        raise DatasetError(f"{path}: the run relabeled rewards with terminal_mode {mode!r}; only 'plain' can be undone")

    # -- rows in chronological order ------------------------------------------------------------
    data = {k: v.numpy() for k, v in buf["data"].items()}
    size, pos, steps = int(buf["size"]), int(buf["pos"]), int(col["steps"])
    rewards_cols = data["rewards"]
    if rewards_cols.ndim != 2 or rewards_cols.shape[1] != len(shifts) or not shifts:
        raise DatasetError(f"{path}: buffer has {rewards_cols.shape[1:]} reward columns, the run record "
                           f"{len(shifts)} shifts")
    if steps < size or (steps > size and pos >= size):
        raise DatasetError(f"{path}: buffer of {size} rows at position {pos} cannot come from {steps} collector steps")
    order = np.arange(size) if steps == size else np.r_[pos:size, 0:pos]
    offset = steps - size  # env-step index of the oldest row still in the buffer

    lengths = np.array([int(e[2]) for e in trainer["train_episodes"]], dtype=np.int64)
    partial_actions = col.get("episode_actions")
    partial = 0 if partial_actions is None else int(partial_actions.shape[0])
    if len(lengths) != int(col["episodes"]) or int(lengths.sum()) + partial != steps:
        raise DatasetError(f"{path}: the episode log ({len(lengths)} episodes, {int(lengths.sum())} + {partial} steps) "
                           f"disagrees with the collector ({col['episodes']} episodes, {steps} steps)")
    log_returns = np.array([float(e[1]) for e in trainer["train_episodes"]], dtype=np.float64)
    all_lengths = np.r_[lengths, [partial]] if partial else lengths
    ends = np.cumsum(all_lengths)
    starts = ends - all_lengths
    finished = np.arange(len(all_lengths)) < len(lengths)
    keep = starts >= offset  # a wrapped ring lost the start of the oldest episode: drop it
    dropped = int(np.sum(~keep & (ends > offset)))

    exact = [m for m, b in enumerate(shifts) if b == 0.0 and scale == 1.0]
    m = exact[0] if exact else 0
    raw = rewards_cols[:, m]
    if not exact:
        raw = ((raw.astype(np.float64) - shifts[m]) / scale).astype(np.float32)

    # -- selection --------------------------------------------------------------------------------
    chosen, cut_ep, excess, want = _select(card, where, all_lengths, keep, f"the buffer at {path}", path)

    seed = int(record.get("seed", 0))
    eps = EpisodeLists()
    for e in chosen:
        e = int(e)
        n = int(all_lengths[e]) - (excess if e == cut_ep else 0)
        rows = order[starts[e] - offset + np.arange(n)]
        o, o2, te = data["observations"][rows], data["next_observations"][rows], data["terminations"][rows] > 0.5
        if not np.array_equal(o2[:-1], o[1:]):
            raise DatasetError(f"{path}: episode {e} is misaligned in the buffer (next_obs[t] != obs[t+1])")
        if te[:-1].any() or (te[-1] and (not finished[e] or n != all_lengths[e])):
            raise DatasetError(f"{path}: episode {e} has a termination before its end")
        r = raw[rows]
        if finished[e] and n == all_lengths[e]:
            # float32 rounding of each stored k*r + b, and of undoing it: relative to |r| + |b|/k per step
            tol = 1e-4 * (1.0 + float(np.abs(r).astype(np.float64).sum()) + n * abs(shifts[m]) / scale)
            if abs(float(r.astype(np.float64).sum()) - log_returns[e]) > tol:
                raise DatasetError(f"{path}: episode {e}'s recovered return {float(r.sum()):.6g} does not match the "
                                   f"logged {log_returns[e]:.6g} (wrong reward shifts in the run record?)")
        tr = np.zeros(n, dtype=bool)
        tr[-1] = not te[-1]  # ended without terminating: a time limit, the run's end, or our cut
        ep_seed = int(np.random.SeedSequence([seed, _RESET_STREAM, e]).generate_state(1)[0])
        eps.add(np.concatenate([o, o2[-1:]]), data["actions"][rows], r.astype(np.float32), te, tr,
                {"seed": ep_seed, "run_episode": e})

    step = {
        "op": "replay",
        "card": card.name,
        "env_id": card.env_id,
        "checkpoint": str(path),
        "checkpoint_step": int(state.get("step", 0)),
        "run_algorithm": record.get("algorithm"),
        "run_seed": seed,
        "run_env_kwargs": (record.get("extra") or {}).get("env_kwargs") or {},
        "run_env_steps": steps,
        "run_shifts": shifts,
        "reward_column": m,
        "rewards_exact": bool(exact),
        **_card_provenance(card, want, dropped),
    }
    return _assemble(card, where, eps, data["observations"].shape[1:], step, record.get("algorithm"), seed, steps,
                     "the buffer's")


def _card_provenance(card: DatasetCard, want: int, dropped: int) -> dict[str, Any]:
    """The provenance fields both replay sources end with: the card's choice and the versions."""
    return {
        "train_command": card.train_command,
        "select": card.replay_select,
        "seed": card.seed,
        "transitions": want,
        "dropped_leading_episodes": dropped,
        "offshift_version": __version__,
        **versions(),
    }


def _select(card: DatasetCard, where: str, all_lengths: np.ndarray, keep: np.ndarray, source: str,
            path: Path | None = None) -> tuple[np.ndarray, int, int, int]:
    """The card's choice of episodes among those kept: ``(chosen, cut episode, rows cut from it, transitions)``."""
    ep_idx = np.flatnonzero(keep)
    available = int(all_lengths[ep_idx].sum())
    want = available if card.transitions is None else int(card.transitions)
    if available == 0:
        raise DatasetError(f"{path if path is not None else source}: the buffer holds no whole episode")
    if want > available:
        raise DatasetError(f"{where}: field 'transitions' is {want} but {source} holds {available} "
                           "transitions in whole episodes")
    if card.replay_select == "episodes":
        drawn = part_rng(card.seed, SELECT, 0).permutation(ep_idx)
        take = np.searchsorted(np.cumsum(all_lengths[drawn]), want) + 1
        chosen, cut_ep = np.sort(drawn[:take]), int(drawn[take - 1])
    else:
        take = np.searchsorted(np.cumsum(all_lengths[ep_idx]), want) + 1
        chosen, cut_ep = ep_idx[:take], int(ep_idx[take - 1])
    excess = int(all_lengths[chosen].sum()) - want
    return chosen, cut_ep, excess, want


def _assemble(card: DatasetCard, where: str, eps: EpisodeLists, obs_shape: tuple[int, ...], step: dict[str, Any],
              algorithm: Any, seed: int, steps: int, whose: str) -> Transitions:
    """Check the env's spaces against the data, then flatten the episodes into a validated dataset."""
    from offshift.envs import make_env

    env = make_env(card.env_id)
    try:
        obs_space, act_space = env.observation_space, env.action_space
        env_spec = env.spec.to_json() if env.spec is not None else None
    finally:
        env.close()
    from gymnasium import spaces

    if not isinstance(obs_space, spaces.Box):
        raise DatasetError(f"{where}: {card.env_id} observations are {obs_space}; a replay dataset needs a Box")
    if tuple(obs_space.shape) != tuple(obs_shape):
        raise DatasetError(f"{where}: {card.env_id} observations are {obs_space.shape}, {whose} {tuple(obs_shape)}")
    # Any, not np.ndarray: mypy checks validated(**arrays) against its allow_nonfinite too
    arrays: dict[str, Any] = flatten_episodes(eps.O, eps.A, eps.R, eps.TE, eps.TR)
    if act_space.dtype is not None and not np.issubdtype(arrays["actions"].dtype, np.integer):
        arrays["actions"] = arrays["actions"].astype(act_space.dtype)

    f32 = np.dtype(np.float32)
    stored_obs_space = spaces.Box(obs_space.low.astype(f32), obs_space.high.astype(f32), dtype=f32)
    meta = card_meta(
        card, env_spec, serialize_space(stored_obs_space), serialize_space(act_space), step,
        {
            "episodes": eps.meta,
            "minari_metadata": {
                "algorithm_name": f"offshift card {card.name}: replay buffer of {algorithm} "
                                  f"(seed {seed}) at env step {steps}",
                "author": ["offshift"],
                "description": card.description or f"replay buffer of an offshift online run on {card.env_id}",
            },
        },
    )
    return Transitions.validated(where=where, meta=meta, **arrays)
