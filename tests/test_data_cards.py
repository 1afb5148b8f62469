"""Dataset cards: every shipped card validates, shipped files match their cards, builds are deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from offshift.collect.generate import build, generate
from offshift.data.cards import DatasetCard, datasets_dir, get_card, list_cards, load_card
from offshift.data.d4rl_io import load_d4rl
from offshift.data.npz_actor import NpzActor, save_actor_npz
from offshift.errors import ConfigError, DatasetError

SHIPPED_MAX_BYTES = 2_100_000


def test_every_card_loads_and_validates():
    cards = list_cards()
    names = {c.name for c in cards}
    for env in ("hopper", "walker2d", "halfcheetah"):
        assert f"{env}-random" in names and f"{env}-random-10k" in names
    assert any(c.env_id == "Pendulum-v1" for c in cards)
    for c in cards:
        assert c.dataset_id.startswith("offshift/") and c.dataset_id.endswith("-v0")
        # shipped data and the random cards are verified; a full-size suite card may be an
        # unbuilt recipe (1M MuJoCo steps to make): `datasets build` prints its checksum;
        # replay cards are cheap to extract, so they always carry one
        if c.shipped or c.source == "replay" or (c.policy == "random" and not c.segments):
            assert c.checksum is not None, f"{c.name} has no checksum"
        assert c.ref_min_score is not None and c.ref_source
    mujoco = [c for c in cards if c.env_id in ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")]
    assert all(c.ref_max_score is not None and "D4RL" in c.ref_source for c in mujoco)


def test_every_card_policy_loads_and_says_how_it_was_trained():
    """Each behaviour policy a card names is a loadable .npz for its env, with [policy_info] beside it."""
    import gymnasium as gym

    for c in list_cards():
        for part in c.parts:
            path = c.policy_path_of(part.policy)
            if path is None:
                continue
            assert path.is_file(), f"{c.name}: {path} missing"
            NpzActor(path, gym.make(c.env_id).action_space)
            assert part.policy_info is not None, f"{c.name}: policy {part.policy} has no [policy_info]"
        if c.source == "replay":
            assert c.train_command and (c.shipped_path is None or c.shipped_path.is_file()), c.name


def test_shipped_files_match_their_cards():
    shipped = [c for c in list_cards() if c.shipped]
    kinds = ("random", "medium", "expert", "medium-replay", "medium-expert", "imitate", "imperfect")
    suite = {f"{env}-{kind}-10k" for env in ("hopper", "walker2d", "halfcheetah") for kind in kinds}
    assert {c.name for c in shipped} >= suite  # the paper-size suite of issue 4, all shipped
    for c in shipped:
        path = c.shipped_path
        assert path.is_file() and path.stat().st_size <= SHIPPED_MAX_BYTES, path
        data = load_d4rl(path)
        assert len(data) == c.transitions
        assert data.checksum() == c.checksum, c.name
        assert data.meta.env_id == c.env_id and data.meta.dataset_id == c.dataset_id
        assert data.meta.ref_min_score == c.ref_min_score
        assert len(data.meta.attrs["episodes"]) == data.num_episodes  # reset seeds recorded


def _card(tmp_path, name="tiny", **kw) -> DatasetCard:
    text = "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in kw.items())
    path = tmp_path / f"{name}.toml"
    path.write_text(text + "\n")
    return load_card(path)


def test_tiny_build_is_deterministic(tmp_path, minari_root):
    card = _card(tmp_path, dataset_id="offshift/tiny-pendulum-v0", env_id="Pendulum-v1", transitions=450, seed=5,
                 action_noise=0.2)
    a = generate(card, progress=False)
    b = generate(card, progress=False)
    assert a.checksum() == b.checksum()
    assert len(a) == 450 and a.num_episodes == 3  # 200-step episodes, the last one cut to fit
    assert a.truncations[a.episode_ends - 1].all() and not a.terminations.any()
    assert a.observations.dtype == np.float32 and a.rewards.dtype == np.float32
    seeds = [m["seed"] for m in a.meta.attrs["episodes"]]
    assert len(set(seeds)) == 3
    other = _card(tmp_path, name="other", dataset_id="offshift/tiny-pendulum-v0", env_id="Pendulum-v1",
                  transitions=450, seed=6)
    assert generate(other, progress=False).checksum() != a.checksum()
    # built twice into fresh roots: same checksum, and what is read back is what was generated
    p1, d1 = build(card, root=tmp_path / "r1", progress=False)
    p2, d2 = build(card, root=tmp_path / "r2", progress=False)
    from offshift.data.minari_io import load_minari_folder

    assert load_minari_folder(p1).checksum() == load_minari_folder(p2).checksum() == a.checksum()


def test_tiny_mujoco_build_is_deterministic(tmp_path):
    card = _card(tmp_path, dataset_id="offshift/tiny-hopper-v0", env_id="Hopper-v5", transitions=200, seed=1)
    a, b = generate(card, progress=False), generate(card, progress=False)
    assert a.checksum() == b.checksum()
    assert a.terminations.any()  # random Hopper falls over
    ends = a.episode_ends - 1
    assert np.all(a.terminations[ends] | a.truncations[ends])


def test_prefix_of_shipped_card_matches_generation():
    """The 10k Pendulum card regenerates exactly (no MuJoCo, so portable across CPUs)."""
    card = get_card("pendulum-random-10k")
    assert generate(card, progress=False).checksum() == card.checksum


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hopper-random-10k", "walker2d-random-10k", "halfcheetah-random-10k"])
def test_mujoco_10k_cards_regenerate_exactly(name):
    card = get_card(name)
    assert generate(card, progress=False).checksum() == card.checksum


def test_checksum_mismatch_leaves_nothing(tmp_path):
    card = _card(tmp_path, dataset_id="offshift/tiny-bad-v0", env_id="Pendulum-v1", transitions=50,
                 checksum="sha256:" + "0" * 64)
    root = tmp_path / "root"
    with pytest.raises(DatasetError, match="checksum.*nothing was written"):
        build(card, root=root, progress=False)
    assert not (root / "offshift").exists() or not any((root / "offshift").iterdir())


def test_existing_build_refused_unless_force(tmp_path):
    card = _card(tmp_path, dataset_id="offshift/tiny-again-v0", env_id="Pendulum-v1", transitions=20)
    build(card, root=tmp_path / "r", progress=False)
    with pytest.raises(DatasetError, match="already exists"):
        build(card, root=tmp_path / "r", progress=False)
    build(card, root=tmp_path / "r", progress=False, force=True)


def test_npz_actor_policy(tmp_path):
    rng = np.random.default_rng(0)
    layers = [(rng.standard_normal((3, 8)), rng.standard_normal(8)),
              (rng.standard_normal((8, 1)), rng.standard_normal(1))]
    save_actor_npz(tmp_path / "actor.npz", layers)
    import gymnasium as gym

    space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    actor = NpzActor(tmp_path / "actor.npz", space)
    obs = np.array([0.1, -0.2, 0.3], np.float32)
    h = np.maximum(obs @ layers[0][0].astype(np.float32) + layers[0][1].astype(np.float32), 0)
    expect = np.tanh(h @ layers[1][0].astype(np.float32) + layers[1][1].astype(np.float32)) * 2.0
    assert np.allclose(actor(obs), expect, atol=1e-6) and actor(obs).dtype == np.float32
    card = _card(tmp_path, dataset_id="offshift/tiny-actor-v0", env_id="Pendulum-v1", transitions=100,
                 policy="actor.npz", action_noise=0.1)
    a, b = generate(card, progress=False), generate(card, progress=False)
    assert a.checksum() == b.checksum()
    assert np.all(np.abs(a.actions) <= 2.0)


def test_npz_actor_rejects_bad_files(tmp_path):
    import gymnasium as gym

    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    np.savez(tmp_path / "bad.npz", w0=np.zeros((3, 4)), b0=np.zeros(4))  # 4 outputs, env has 2
    with pytest.raises(ConfigError, match="last layer has 4 outputs"):
        NpzActor(tmp_path / "bad.npz", space)
    np.savez(tmp_path / "pickled.npz", w0=np.array([object()], dtype=object))
    with pytest.raises(ConfigError, match="cannot read policy file"):
        NpzActor(tmp_path / "pickled.npz", space)


@pytest.mark.parametrize("given, missing", [("obs_mean", "obs_std"), ("obs_std", "obs_mean")])
def test_npz_actor_needs_both_normalisation_fields(tmp_path, given, missing):
    # obs_mean alone failed at the first action (None.astype), obs_std alone was ignored
    import gymnasium as gym

    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    np.savez(tmp_path / "half.npz", w0=np.zeros((3, 2)), b0=np.zeros(2), **{given: np.ones(3)})
    with pytest.raises(ConfigError, match=f"field '{missing}' is missing"):
        NpzActor(tmp_path / "half.npz", space)
    np.savez(tmp_path / "both.npz", w0=np.eye(3, 2), b0=np.zeros(2), obs_mean=np.ones(3), obs_std=np.full(3, 2.0))
    obs = np.array([3.0, 5.0, 0.0], np.float32)
    assert np.allclose(NpzActor(tmp_path / "both.npz", space)(obs), np.tanh([1.0, 2.0]))


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"env_id": "Pendulum-v1", "transitions": 10}, "required field 'dataset_id'"),
        ({"dataset_id": "bad id", "env_id": "Pendulum-v1", "transitions": 10}, "field 'dataset_id'"),
        ({"dataset_id": "offshift/x-v0", "env_id": "Pendulum-v1", "transitions": 0}, "field 'transitions'"),
        ({"dataset_id": "offshift/x-v0", "env_id": "Pendulum-v1", "transitions": 5, "action_noise": -1.0},
         "action_noise"),
        ({"dataset_id": "offshift/x-v0", "env_id": "Pendulum-v1", "transitions": 5, "polcy": "random"},
         "unknown field"),
        ({"dataset_id": "offshift/x-v0", "env_id": "Pendulum-v1", "transitions": 5, "policy": "x.pt"},
         "field 'policy'"),
    ],
)
def test_bad_cards(tmp_path, fields, match):
    with pytest.raises(ConfigError, match=match):
        _card(tmp_path, **fields)


def test_datasets_dir_is_the_repo_folder():
    assert (datasets_dir() / "hopper-random.toml").is_file()
