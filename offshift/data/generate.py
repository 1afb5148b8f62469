"""Generate a dataset from a card, deterministically, and build it into the local Minari root.

Determinism: three generators derive from the card's seed, each with one job --
``default_rng([seed, 0])`` draws each episode's reset seed (recorded per episode, as
Minari's ``DataCollector`` does), ``[seed, 1]`` drives the random behaviour policy and
``[seed, 2]`` the action noise. No global RNG state is touched, so the same card gives the
same arrays (checksum) on the same library versions. MuJoCo results can differ in the last
bits across MuJoCo/gymnasium versions or CPUs, which the checksum check reports.

Collection follows gymnasium's contract: ``terminated`` becomes ``terminations`` and
``truncated`` (time limit) becomes ``truncations``; the final episode is cut to fit the
card's transition count and marked truncated (its next observation is real).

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
from offshift.data.cards import DatasetCard
from offshift.data.minari_io import flatten_episodes, minari_root, save_minari
from offshift.data.transitions import DatasetMeta, Transitions
from offshift.errors import ConfigError, DatasetError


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


def make_policy(card: DatasetCard, action_space: Any, rng: np.random.Generator) -> Callable[[np.ndarray], Any]:
    from gymnasium import spaces

    if card.policy_path is not None:
        return NpzActor(card.policy_path, action_space)
    if isinstance(action_space, spaces.Discrete):
        lo, n = int(action_space.start), int(action_space.n)
        return lambda obs: int(rng.integers(lo, lo + n))
    low, high = action_space.low, action_space.high
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ConfigError(f"{card.path}: a random policy needs a bounded action space, {card.env_id} has {action_space}")
    dtype = action_space.dtype
    return lambda obs: rng.uniform(low, high).astype(dtype)


# -- generation ---------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("gymnasium", "mujoco", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def generate(card: DatasetCard, *, progress: bool = True) -> Transitions:
    """Roll out the card's behaviour policy and return the data (nothing is written)."""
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
    discrete = isinstance(act_space, spaces.Discrete)
    reset_rng = np.random.default_rng([card.seed, 0])
    policy = make_policy(card, act_space, np.random.default_rng([card.seed, 1]))
    noise_rng = np.random.default_rng([card.seed, 2])
    std = float(card.action_noise)
    obs_dtype, rew_dtype = np.dtype(card.observation_dtype), np.dtype(card.reward_dtype)

    O: list[np.ndarray] = []
    A: list[np.ndarray] = []
    R: list[np.ndarray] = []
    TE: list[np.ndarray] = []
    TR: list[np.ndarray] = []
    seeds: list[int] = []
    n = 0
    with tqdm(total=card.transitions, unit="step", desc=f"build {card.name}", disable=not progress, leave=False) as bar:
        while n < card.transitions:
            ep_seed = int(reset_rng.integers(0, 2**31 - 1))
            obs, _ = env.reset(seed=ep_seed)
            o, a_list, r, te, tr = [obs], [], [], [], []
            while True:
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
                if n >= card.transitions:
                    tr[-1] = True  # cut to fit: a time limit of our own, the next observation is real
                    break
            seeds.append(ep_seed)
            O.append(np.asarray(o, dtype=obs_dtype))
            A.append(np.asarray(a_list, dtype=np.int64 if discrete else act_space.dtype))
            R.append(np.asarray(r, dtype=rew_dtype))
            TE.append(np.asarray(te, dtype=bool))
            TR.append(np.asarray(tr, dtype=bool))
            bar.update(len(r))
    env_spec = env.spec.to_json() if env.spec is not None else None
    env.close()
    arrays = flatten_episodes(O, A, R, TE, TR)
    stored_obs_space = spaces.Box(obs_space.low.astype(obs_dtype), obs_space.high.astype(obs_dtype), dtype=obs_dtype)
    step = {
        "op": "generate",
        "card": card.name,
        "env_id": card.env_id,
        "policy": card.policy,
        "action_noise": std,
        "seed": card.seed,
        "transitions": card.transitions,
        "offshift_version": __version__,
        **_versions(),
    }
    meta = DatasetMeta(
        dataset_id=card.dataset_id,
        env_id=card.env_id,
        env_spec=env_spec,
        observation_space=serialize_space(stored_obs_space),
        action_space=serialize_space(act_space),
        ref_min_score=card.ref_min_score,
        ref_max_score=card.ref_max_score,
        ref_source=card.ref_source,
        source=f"card:{card.name}",
        provenance=(step,),
        attrs={
            "episodes": [{"seed": s} for s in seeds],
            "minari_metadata": {
                "algorithm_name": f"offshift card {card.name}: policy={card.policy}, action_noise={std}",
                "author": ["offshift"],
                "description": card.description or f"{card.policy} policy on {card.env_id}",
            },
        },
    )
    return Transitions.validated(where=str(card.path), meta=meta, **arrays)


def check_checksum(card: DatasetCard, data: Transitions) -> str:
    """Compare with the card; raise :class:`DatasetError` on a mismatch. Returns the checksum."""
    got = data.checksum()
    if card.checksum is not None and got != card.checksum:
        versions = ", ".join(f"{k} {v}" for k, v in _versions().items())
        made = ", ".join(f"{k} {v}" for k, v in dict(card.generated_with).items()) or "unknown versions"
        raise DatasetError(
            f"{card.path}: generated data has checksum {got} but the card expects {card.checksum} "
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
) -> tuple[Path, Transitions]:
    """Generate ``card`` into the local Minari root (checksum-verified); optionally a D4RL copy too."""
    from offshift.data.d4rl_io import save_d4rl

    base = Path(root) if root is not None else minari_root()
    dest = base / card.dataset_id
    if dest.exists() and not force:
        raise DatasetError(f"{dest}: Minari dataset '{card.dataset_id}' already exists (pass --force to rebuild it)")
    if d4rl_path is not None and Path(d4rl_path).exists() and not force:
        raise DatasetError(f"{d4rl_path}: file already exists (pass --force to replace it)")
    data = generate(card, progress=progress)
    check_checksum(card, data)
    path = save_minari(data, card.dataset_id, root=base, force=force, data_format=card.data_format, verify=True)
    if d4rl_path is not None:
        save_d4rl(data, d4rl_path, force=force, compression="gzip")
    return path, data
