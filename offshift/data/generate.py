"""Make a card's dataset, deterministically, and build it into the local Minari root.

Generated cards (``source = "generate"``, the default) roll out behaviour policies.
Determinism: each part of the card -- a single-policy card has one, a mixture one per
``[[segments]]`` table -- draws from four generators derived from the card's seed and the
part's index ``i``, each with one job (stream ``s``)::

    s = 0  each episode's reset seed (recorded per episode, as Minari's DataCollector does)
    s = 1  the random behaviour policy
    s = 2  the action noise (Gaussian for Box actions, epsilon-greedy for Discrete)
    s = 3  the random-action coin and the uniformly random action (``random_action_prob``)

    part 0: numpy.random.default_rng([seed, s])       part i >= 1: default_rng([seed, s, i])

so a single-policy card and a one-segment mixture give the same data, and the existing
cards' checksums predate (and are unchanged by) mixtures and ``random_action_prob``. No
global RNG state is touched, so the same card gives the same arrays (checksum) on the same
library versions. MuJoCo results can differ in the last bits across MuJoCo/gymnasium
versions or CPUs, which the checksum check reports.

Collection follows gymnasium's contract: ``terminated`` becomes ``terminations`` and
``truncated`` (time limit) becomes ``truncations``; the final episode of every part is cut
to fit the part's transition count and marked truncated (its next observation is real), so
no episode spans two segments. Parts are concatenated in order; ``meta.attrs["segments"]``
records where each starts.

The action of one step, following BCQ's buffer generation (sfujim/BCQ,
``continuous_BCQ/main.py`` ``interact_with_environment``: ``if np.random.uniform(0, 1) <
rand_action_p: action = env.action_space.sample() else: action = (policy(state) +
N(0, max_action * gaussian_std)).clip(-max_action, max_action)``, defaults
``rand_action_p = 0.3``, ``gaussian_std = 0.3``; the older ``generate_buffer.py`` has the same
with ``noise1 = 0.3`` (probability) and ``noise2 = 0.3`` (std))::

    with probability random_action_prob:  a uniform random action (no Gaussian noise)
    otherwise:                            clip(policy(s) + N(0, action_noise^2), low, high)

``action_noise`` is an absolute std (BCQ scales it by ``max_action``, which is 1 for Hopper,
Walker2d and HalfCheetah, so BCQ's "imperfect" is ``action_noise = 0.3, random_action_prob =
0.3`` there, and "imitate" is both 0). For Discrete actions ``action_noise`` is an epsilon.

Replay cards (``source = "replay"``) take the replay buffer of an ``offshift online`` run
from its checkpoint: see :func:`replay_transitions`.

Behaviour policy files (``policy = "policies/NAME.npz"`` in a card) hold a plain MLP actor,
read with ``numpy.load(allow_pickle=False)`` -- no pickle, no torch needed::

    w0 [in, h0]  b0 [h0]  w1 [h0, h1]  b1 [h1] ...  w{L-1} [h, out]  b{L-1} [out]
    activation   0-d string, hidden activation: "relu" (default) or "tanh"
    action_scale [act_dim], action_bias [act_dim]   (optional; default from the action bounds)
    obs_mean [obs_dim], obs_std [obs_dim]           (optional input normalisation)

Weights are ``[in, out]`` (``y = x @ w + b``), the layout of one member of
:class:`offshift.nets.VectorizedLinear`. Continuous action spaces:
``action = tanh(y) * action_scale + action_bias`` (TD3's actor); Discrete: ``argmax(y)``.
Computed in float32. :func:`save_actor_npz` writes the format.
"""

from __future__ import annotations

import importlib.metadata
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from offshift import __version__
from offshift.data.cards import DatasetCard, Segment
from offshift.data.minari_io import flatten_episodes, minari_root, save_minari
from offshift.data.transitions import DatasetMeta, Transitions
from offshift.errors import CheckpointError, ConfigError, DatasetError


# -- behaviour policies -----------------------------------------------------------------
class NpzActor:
    """A tanh-MLP actor loaded from the ``.npz`` format in the module docstring."""

    def __init__(self, path: str | os.PathLike[str], action_space: Any) -> None:
        from gymnasium import spaces

        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{self.path}: cannot read policy file ({exc})") from None
        layers = []
        i = 0
        while f"w{i}" in arrays:
            if f"b{i}" not in arrays:
                raise ConfigError(f"{self.path}: field 'b{i}' is missing (every w{i} needs a bias)")
            w, b = arrays[f"w{i}"].astype(np.float32), arrays[f"b{i}"].astype(np.float32)
            if w.ndim != 2 or b.shape != (w.shape[1],):
                raise ConfigError(f"{self.path}: field 'w{i}'/'b{i}' must be [in, out] and [out], got {w.shape} {b.shape}")
            if layers and layers[-1][0].shape[1] != w.shape[0]:
                raise ConfigError(f"{self.path}: field 'w{i}' takes {w.shape[0]} inputs, previous layer gives {layers[-1][0].shape[1]}")
            layers.append((w, b))
            i += 1
        if not layers:
            raise ConfigError(f"{self.path}: no layers (expected arrays w0, b0, w1, b1, ...)")
        self.layers = layers
        act = str(arrays["activation"]) if "activation" in arrays else "relu"
        if act not in ("relu", "tanh"):
            raise ConfigError(f"{self.path}: field 'activation' must be relu or tanh, got {act!r}")
        self.activation = act
        self.obs_mean = arrays.get("obs_mean")
        self.obs_std = arrays.get("obs_std")
        self.discrete = isinstance(action_space, spaces.Discrete)
        out = layers[-1][0].shape[1]
        if self.discrete:
            if out != action_space.n:
                raise ConfigError(f"{self.path}: last layer has {out} outputs, the env has {action_space.n} actions")
            self.start = int(action_space.start)
        else:
            if (out,) != action_space.shape:
                raise ConfigError(f"{self.path}: last layer has {out} outputs, the action space is {action_space.shape}")
            low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
            self.scale = arrays.get("action_scale", ((high - low) / 2).astype(np.float32)).astype(np.float32)
            self.bias = arrays.get("action_bias", ((high + low) / 2).astype(np.float32)).astype(np.float32)
            self.dtype = action_space.dtype

    def __call__(self, obs: np.ndarray) -> Any:
        x = np.asarray(obs, dtype=np.float32).reshape(-1)
        if self.obs_mean is not None:
            x = (x - self.obs_mean.astype(np.float32)) / self.obs_std.astype(np.float32)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0) if self.activation == "relu" else np.tanh(x)
        if self.discrete:
            return int(np.argmax(x)) + self.start
        return (np.tanh(x) * self.scale + self.bias).astype(self.dtype)


def save_actor_npz(
    path: str | os.PathLike[str],
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    activation: str = "relu",
    action_scale: np.ndarray | None = None,
    action_bias: np.ndarray | None = None,
    obs_mean: np.ndarray | None = None,
    obs_std: np.ndarray | None = None,
) -> None:
    """Write an actor in the ``.npz`` format (weights ``[in, out]``, float32)."""
    arrays: dict[str, np.ndarray] = {"activation": np.array(activation)}
    for i, (w, b) in enumerate(layers):
        arrays[f"w{i}"] = np.asarray(w, dtype=np.float32)
        arrays[f"b{i}"] = np.asarray(b, dtype=np.float32).reshape(-1)
    for name, v in (("action_scale", action_scale), ("action_bias", action_bias), ("obs_mean", obs_mean), ("obs_std", obs_std)):
        if v is not None:
            arrays[name] = np.asarray(v, dtype=np.float32)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def make_policy(
    card: DatasetCard, action_space: Any, rng: np.random.Generator, *, policy: str | None = None
) -> Callable[[np.ndarray], Any]:
    """The behaviour policy ``policy`` (default: the card's): an :class:`NpzActor` or uniform random."""
    from gymnasium import spaces

    name = card.policy if policy is None else policy
    path = card.policy_path_of(name)
    if path is not None:
        return NpzActor(path, action_space)
    if isinstance(action_space, spaces.Discrete):
        lo, n = int(action_space.start), int(action_space.n)
        return lambda obs: int(rng.integers(lo, lo + n))
    low, high = _bounds(card, action_space, "a random policy")
    dtype = action_space.dtype
    return lambda obs: rng.uniform(low, high).astype(dtype)


def _bounds(card: DatasetCard, action_space: Any, what: str) -> tuple[np.ndarray, np.ndarray]:
    low, high = action_space.low, action_space.high
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ConfigError(f"{card.path}: {what} needs a bounded action space, {card.env_id} has {action_space}")
    return low, high


# -- generation ---------------------------------------------------------------------------
_RESET, _POLICY, _NOISE, _RANDOM_ACTION, _SELECT = 0, 1, 2, 3, 4


def part_rng(seed: int, stream: int, part: int) -> np.random.Generator:
    """Generator of ``stream`` for part ``part`` of a card (see the module docstring)."""
    return np.random.default_rng([seed, stream] if part == 0 else [seed, stream, part])


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("gymnasium", "mujoco", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


class _Episodes:
    """Per-episode arrays collected so far (T+1 observations each)."""

    def __init__(self) -> None:
        self.O: list[np.ndarray] = []
        self.A: list[np.ndarray] = []
        self.R: list[np.ndarray] = []
        self.TE: list[np.ndarray] = []
        self.TR: list[np.ndarray] = []
        self.meta: list[dict[str, Any]] = []

    def add(self, o: np.ndarray, a: np.ndarray, r: np.ndarray, te: np.ndarray, tr: np.ndarray, meta: dict[str, Any]) -> None:
        self.O.append(o)
        self.A.append(a)
        self.R.append(r)
        self.TE.append(te)
        self.TR.append(tr)
        self.meta.append(meta)


def _rollout(card: DatasetCard, env: Any, part: Segment, index: int, out: _Episodes, bar: Any) -> None:
    """Collect ``part.transitions`` transitions of one part into ``out``."""
    from gymnasium import spaces

    act_space = env.action_space
    discrete = isinstance(act_space, spaces.Discrete)
    reset_rng = part_rng(card.seed, _RESET, index)
    policy = make_policy(card, act_space, part_rng(card.seed, _POLICY, index), policy=part.policy)
    noise_rng = part_rng(card.seed, _NOISE, index)
    random_rng = part_rng(card.seed, _RANDOM_ACTION, index)
    std, p_random = float(part.action_noise), float(part.random_action_prob)
    if p_random > 0 and not discrete:
        low, high = _bounds(card, act_space, "random_action_prob")
    obs_dtype, rew_dtype = np.dtype(card.observation_dtype), np.dtype(card.reward_dtype)
    tag = {"segment": index} if card.segments else {}

    n = 0
    while n < part.transitions:
        ep_seed = int(reset_rng.integers(0, 2**31 - 1))
        obs, _ = env.reset(seed=ep_seed)
        o, a_list, r, te, tr = [obs], [], [], [], []
        while True:
            # BCQ's order (module docstring): the coin first; a random action gets no Gaussian noise.
            if p_random > 0 and random_rng.random() < p_random:
                if discrete:
                    a = int(random_rng.integers(act_space.start, act_space.start + act_space.n))
                else:
                    a = random_rng.uniform(low, high).astype(act_space.dtype)
            else:
                a = policy(obs)
                if std > 0:
                    if discrete:
                        if noise_rng.random() < std:
                            a = int(noise_rng.integers(act_space.start, act_space.start + act_space.n))
                    else:
                        a = np.clip(a + noise_rng.normal(0.0, std, size=a.shape), act_space.low, act_space.high)
                        a = a.astype(act_space.dtype)
            obs, rew, terminated, truncated, _ = env.step(a)
            o.append(obs)
            a_list.append(a)
            r.append(rew)
            te.append(bool(terminated))
            tr.append(bool(truncated))
            n += 1
            if terminated or truncated:
                break
            if n >= part.transitions:
                tr[-1] = True  # cut to fit: a time limit of our own, the next observation is real
                break
        out.add(
            np.asarray(o, dtype=obs_dtype),
            np.asarray(a_list, dtype=np.int64 if discrete else act_space.dtype),
            np.asarray(r, dtype=rew_dtype),
            np.asarray(te, dtype=bool),
            np.asarray(tr, dtype=bool),
            {"seed": ep_seed, **tag},
        )
        bar.update(len(r))


def _part_dict(p: Segment) -> dict[str, Any]:
    return {"policy": p.policy, "action_noise": float(p.action_noise),
            "random_action_prob": float(p.random_action_prob), "transitions": p.transitions}


def generate(
    card: DatasetCard, *, progress: bool = True, checkpoint: str | os.PathLike[str] | None = None
) -> Transitions:
    """Make the card's data and return it (nothing is written).

    Generated cards roll out their behaviour policies; replay cards read ``checkpoint``
    (default: the card's ``run_checkpoint``), see :func:`replay_transitions`.
    """
    if card.source == "replay":
        return replay_transitions(card, checkpoint=checkpoint)
    import gymnasium as gym
    from gymnasium import spaces
    from tqdm import tqdm

    from minari.serialization import serialize_space

    try:
        env = gym.make(card.env_id)
    except Exception as exc:
        raise ConfigError(f"{card.path}: field 'env_id': cannot make '{card.env_id}' ({type(exc).__name__}: {exc})") from None
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, spaces.Box):
        raise ConfigError(f"{card.path}: {card.env_id} has a {type(obs_space).__name__} observation space; cards need a Box")
    if not isinstance(act_space, (spaces.Box, spaces.Discrete)):
        raise ConfigError(f"{card.path}: {card.env_id} has a {type(act_space).__name__} action space; cards need Box or Discrete")
    obs_dtype = np.dtype(card.observation_dtype)
    parts = card.parts
    eps = _Episodes()
    seg_rows: list[dict[str, Any]] = []
    with tqdm(total=card.transitions, unit="step", desc=f"build {card.name}", disable=not progress, leave=False) as bar:
        for i, part in enumerate(parts):
            start_row, start_ep = sum(len(r) for r in eps.R), len(eps.R)
            _rollout(card, env, part, i, eps, bar)
            seg_rows.append({**_part_dict(part), "start": start_row, "episodes": len(eps.R) - start_ep})
    env_spec = env.spec.to_json() if env.spec is not None else None
    env.close()
    arrays = flatten_episodes(eps.O, eps.A, eps.R, eps.TE, eps.TR)
    stored_obs_space = spaces.Box(obs_space.low.astype(obs_dtype), obs_space.high.astype(obs_dtype), dtype=obs_dtype)
    step: dict[str, Any] = {"op": "generate", "card": card.name, "env_id": card.env_id}
    if card.segments:
        step["segments"] = [_part_dict(p) for p in parts]
        label = "; ".join(f"{p.policy} (noise {p.action_noise:g}, random {p.random_action_prob:g}, {p.transitions})" for p in parts)
    else:
        step.update(policy=card.policy, action_noise=float(card.action_noise), random_action_prob=float(card.random_action_prob))
        label = f"policy={card.policy}, action_noise={card.action_noise:g}, random_action_prob={card.random_action_prob:g}"
    step.update(seed=card.seed, transitions=card.transitions, offshift_version=__version__, **_versions())
    attrs: dict[str, Any] = {
        "episodes": eps.meta,
        "minari_metadata": {
            "algorithm_name": f"offshift card {card.name}: {label}",
            "author": ["offshift"],
            "description": card.description or f"behaviour policy {card.policy_label} on {card.env_id}",
        },
    }
    if card.segments:
        attrs["segments"] = seg_rows
    meta = _card_meta(card, env_spec, serialize_space(stored_obs_space), serialize_space(act_space), step, attrs)
    return Transitions.validated(where=str(card.path), meta=meta, **arrays)


# -- replay cards ---------------------------------------------------------------------------
def replay_transitions(card: DatasetCard, *, checkpoint: str | os.PathLike[str] | None = None) -> Transitions:
    """The replay buffer of an ``offshift online`` run, read from one of its checkpoints.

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

    from offshift.envs import make_env
    from offshift.online import _RESET_STREAM
    from offshift.train import CHECKPOINT_FORMAT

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
    if not isinstance(col, dict) or not isinstance(buf, dict) or not isinstance(buf.get("data"), dict):
        raise CheckpointError(f"{path}: no replay buffer with data and no collector state (not an `offshift online` run)")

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
        raise DatasetError(f"{where}: field 'env_id' is {card.env_id} but the run at {path} trained on {record.get('env_id')}")
    shifts = [float(b) for b in record.get("shifts") or ()]
    scale, mode = float(record.get("scale", 1.0)), record.get("terminal_mode", "plain")
    if mode != "plain":
        raise DatasetError(f"{path}: the run relabeled rewards with terminal_mode {mode!r}; only 'plain' can be undone")

    # -- rows in chronological order ------------------------------------------------------------
    data = {k: v.numpy() for k, v in buf["data"].items()}
    size, pos, steps = int(buf["size"]), int(buf["pos"]), int(col["steps"])
    rewards_cols = data["rewards"]
    if rewards_cols.ndim != 2 or rewards_cols.shape[1] != len(shifts) or not shifts:
        raise DatasetError(f"{path}: buffer has {rewards_cols.shape[1:]} reward columns, the run record {len(shifts)} shifts")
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
    ep_idx = np.flatnonzero(keep)
    available = int(all_lengths[ep_idx].sum())
    want = available if card.transitions is None else int(card.transitions)
    if available == 0:
        raise DatasetError(f"{path}: the buffer holds no whole episode")
    if want > available:
        raise DatasetError(f"{where}: field 'transitions' is {want} but the buffer at {path} holds {available} "
                           "transitions in whole episodes")
    if card.replay_select == "episodes":
        drawn = part_rng(card.seed, _SELECT, 0).permutation(ep_idx)
        take = np.searchsorted(np.cumsum(all_lengths[drawn]), want) + 1
        chosen, cut_ep = np.sort(drawn[:take]), int(drawn[take - 1])
    else:
        take = np.searchsorted(np.cumsum(all_lengths[ep_idx]), want) + 1
        chosen, cut_ep = ep_idx[:take], int(ep_idx[take - 1])
    excess = int(all_lengths[chosen].sum()) - want

    seed = int(record.get("seed", 0))
    eps = _Episodes()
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

    env = make_env(card.env_id)
    try:
        from minari.serialization import serialize_space

        obs_space, act_space = env.observation_space, env.action_space
        env_spec = env.spec.to_json() if env.spec is not None else None
    finally:
        env.close()
    if tuple(obs_space.shape) != tuple(data["observations"].shape[1:]):
        raise DatasetError(f"{where}: {card.env_id} observations are {obs_space.shape}, the buffer's "
                           f"{data['observations'].shape[1:]}")
    arrays = flatten_episodes(eps.O, eps.A, eps.R, eps.TE, eps.TR)
    if act_space.dtype is not None and not np.issubdtype(arrays["actions"].dtype, np.integer):
        arrays["actions"] = arrays["actions"].astype(act_space.dtype)
    from gymnasium import spaces

    f32 = np.dtype(np.float32)
    stored_obs_space = spaces.Box(obs_space.low.astype(f32), obs_space.high.astype(f32), dtype=f32)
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
        "train_command": card.train_command,
        "select": card.replay_select,
        "seed": card.seed,
        "transitions": want,
        "dropped_leading_episodes": dropped,
        "offshift_version": __version__,
        **_versions(),
    }
    meta = _card_meta(
        card, env_spec, serialize_space(stored_obs_space), serialize_space(act_space), step,
        {
            "episodes": eps.meta,
            "minari_metadata": {
                "algorithm_name": f"offshift card {card.name}: replay buffer of {record.get('algorithm')} "
                                  f"(seed {seed}) at env step {steps}",
                "author": ["offshift"],
                "description": card.description or f"replay buffer of an offshift online run on {card.env_id}",
            },
        },
    )
    return Transitions.validated(where=where, meta=meta, **arrays)


def _card_meta(card: DatasetCard, env_spec: str | None, obs_space: str, act_space: str,
               step: dict[str, Any], attrs: dict[str, Any]) -> DatasetMeta:
    """The metadata every dataset built from a card carries (ids, spaces, references, provenance)."""
    return DatasetMeta(
        dataset_id=card.dataset_id,
        env_id=card.env_id,
        env_spec=env_spec,
        observation_space=obs_space,
        action_space=act_space,
        ref_min_score=card.ref_min_score,
        ref_max_score=card.ref_max_score,
        ref_source=card.ref_source,
        source=f"card:{card.name}",
        provenance=(step,),
        attrs=attrs,
    )


def check_checksum(card: DatasetCard, data: Transitions) -> str:
    """Compare with the card; raise :class:`DatasetError` on a mismatch. Returns the checksum."""
    got = data.checksum()
    if card.checksum is not None and got != card.checksum:
        versions = ", ".join(f"{k} {v}" for k, v in _versions().items())
        made = ", ".join(f"{k} {v}" for k, v in dict(card.generated_with).items()) or "unknown versions"
        raise DatasetError(
            f"{card.path}: {'extracted' if card.source == 'replay' else 'generated'} data has checksum {got} but the card expects {card.checksum} "
            f"(card made with {made}; here {versions}); nothing was written"
        )
    return got


def build(
    card: DatasetCard,
    *,
    force: bool = False,
    root: str | os.PathLike[str] | None = None,
    progress: bool = True,
    d4rl_path: str | os.PathLike[str] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
) -> tuple[Path, Transitions]:
    """Make ``card``'s data into the local Minari root (checksum-verified); optionally a D4RL copy too.

    ``checkpoint`` replaces a replay card's ``run_checkpoint`` (the checksum still applies).
    """
    from offshift.data.d4rl_io import save_d4rl

    base = Path(root) if root is not None else minari_root()
    dest = base / card.dataset_id
    if dest.exists() and not force:
        raise DatasetError(f"{dest}: Minari dataset '{card.dataset_id}' already exists (pass --force to rebuild it)")
    if d4rl_path is not None and Path(d4rl_path).exists() and not force:
        raise DatasetError(f"{d4rl_path}: file already exists (pass --force to replace it)")
    if checkpoint is not None and card.source != "replay":
        raise ConfigError(f"{card.path}: a checkpoint only applies to source = \"replay\" cards")
    data = generate(card, progress=progress, checkpoint=checkpoint)
    check_checksum(card, data)
    path = save_minari(data, card.dataset_id, root=base, force=force, data_format=card.data_format, verify=True)
    if d4rl_path is not None:
        save_d4rl(data, d4rl_path, force=force, compression="gzip")
    return path, data
