"""Behaviour-policy rollouts: a generated card's data, the same arrays for the same card.

Generated cards (``source = "generate"``, the default) roll out behaviour policies -- uniform
random, or an ``.npz`` actor (:mod:`offshift.data.npz_actor`) -- with the card's noise. Seeds:
:mod:`offshift.collect.common` (four streams per card part), so the same card gives the same
arrays (checksum) on the same library versions. MuJoCo results can differ in the last bits
across MuJoCo/gymnasium versions or CPUs, which the checksum check reports.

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
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from offshift import __version__
from offshift.collect.common import NOISE, POLICY, RANDOM_ACTION, RESET, EpisodeLists, card_meta, part_rng, versions
from offshift.data._minari_compat import serialize_space
from offshift.data.cards import DatasetCard, Segment
from offshift.data.minari_layout import flatten_episodes
from offshift.data.npz_actor import NpzActor
from offshift.data.transitions import Transitions
from offshift.errors import ConfigError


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


def _rollout(card: DatasetCard, env: Any, part: Segment, index: int, out: EpisodeLists, bar: Any) -> None:
    """Collect ``part.transitions`` transitions of one part into ``out``."""
    from gymnasium import spaces

    act_space = env.action_space
    discrete = isinstance(act_space, spaces.Discrete)
    reset_rng = part_rng(card.seed, RESET, index)
    policy = make_policy(card, act_space, part_rng(card.seed, POLICY, index), policy=part.policy)
    noise_rng = part_rng(card.seed, NOISE, index)
    random_rng = part_rng(card.seed, RANDOM_ACTION, index)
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
        a: Any  # an int (Discrete) or an array (Box)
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


def rollout_transitions(card: DatasetCard, *, progress: bool = True) -> Transitions:
    """Roll out a generated card's behaviour policies and return the data (nothing is written)."""
    import gymnasium as gym
    from gymnasium import spaces
    from tqdm import tqdm

    try:
        env = gym.make(card.env_id)
    except Exception as exc:
        raise ConfigError(f"{card.path}: field 'env_id': cannot make '{card.env_id}' "
                          f"({type(exc).__name__}: {exc})") from None
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, spaces.Box):
        raise ConfigError(f"{card.path}: {card.env_id} has a {type(obs_space).__name__} observation space; "
                          "cards need a Box")
    if not isinstance(act_space, (spaces.Box, spaces.Discrete)):
        raise ConfigError(f"{card.path}: {card.env_id} has a {type(act_space).__name__} action space; cards "
                          "need Box or Discrete")
    obs_dtype = np.dtype(card.observation_dtype)
    parts = card.parts
    eps = EpisodeLists()
    seg_rows: list[dict[str, Any]] = []
    with tqdm(total=card.transitions, unit="step", desc=f"build {card.name}", disable=not progress, leave=False) as bar:
        for i, part in enumerate(parts):
            start_row, start_ep = sum(len(r) for r in eps.R), len(eps.R)
            _rollout(card, env, part, i, eps, bar)
            seg_rows.append({**_part_dict(part), "start": start_row, "episodes": len(eps.R) - start_ep})
    env_spec = env.spec.to_json() if env.spec is not None else None
    env.close()
    # Any, not np.ndarray: mypy checks validated(**arrays) against its allow_nonfinite too
    arrays: dict[str, Any] = flatten_episodes(eps.O, eps.A, eps.R, eps.TE, eps.TR)
    stored_obs_space = spaces.Box(obs_space.low.astype(obs_dtype), obs_space.high.astype(obs_dtype), dtype=obs_dtype)
    step: dict[str, Any] = {"op": "generate", "card": card.name, "env_id": card.env_id}
    if card.segments:
        step["segments"] = [_part_dict(p) for p in parts]
        label = "; ".join(f"{p.policy} (noise {p.action_noise:g}, random {p.random_action_prob:g}, "
                          f"{p.transitions})" for p in parts)
    else:
        step.update(policy=card.policy, action_noise=float(card.action_noise),
                    random_action_prob=float(card.random_action_prob))
        label = (f"policy={card.policy}, action_noise={card.action_noise:g}, "
                 f"random_action_prob={card.random_action_prob:g}")
    step.update(seed=card.seed, transitions=card.transitions, offshift_version=__version__, **versions())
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
    meta = card_meta(card, env_spec, serialize_space(stored_obs_space), serialize_space(act_space), step, attrs)
    return Transitions.validated(where=str(card.path), meta=meta, **arrays)
