"""A D4RL-style dataset suite made from one ``offshift online --algo td3`` run.

No dataset can be downloaded on an offline machine, so the project makes its own suite from
its own TD3 run per environment (``offshift datasets suite RUN --name hopper``):

* **expert** -- the checkpoint with the best evaluation return in ``RUN/eval.csv`` (among
  those whose checkpoint file still exists).
* **medium** -- the earliest checkpoint before the expert's whose evaluation return lies in
  [1/3, 1/2] of the expert's (D4RL: "a policy trained to about a third of expert
  performance"; the issue: "a third to half"); if none lies in the band, the earlier
  checkpoint whose return is nearest 5/12 of the expert's.

From those two actors (exported to ``datasets/policies/NAME-{medium,expert}.npz``) it writes
twelve cards, each at full size and as ``-10k`` (the paper's size):

=================  ==============================================================  ==========
card               data                                                            full size
=================  ==============================================================  ==========
``medium``         medium actor, Gaussian action noise 0.1                         1M
``expert``         expert actor, Gaussian action noise 0.1                         1M
``medium-replay``  the replay buffer held by the medium checkpoint                 all of it
``medium-expert``  ``medium`` then ``expert`` (two segments)                       1M + 1M
``imitate``        expert actor, no noise (BCQ's imitation setting)                1M
``imperfect``      expert actor, noise 0.3 and random-action probability 0.3       1M
=================  ==============================================================  ==========

The noise 0.1 of medium/expert is TD3's own exploration noise: D4RL sampled its SAC policies'
stochastic actions, a deterministic TD3 actor needs noise to play that part. ``imitate`` and
``imperfect`` follow BCQ (sfujim/BCQ ``continuous_BCQ/main.py``: ``gaussian_std = 0.3``,
``rand_action_p = 0.3``; see :mod:`offshift.collect.rollout`). The ``-10k`` replay card keeps a
seeded subset of whole episodes (``replay_select = "episodes"``), because TD3's first 25k
steps are uniform random actions.

With ``ship=True`` every ``-10k`` card is generated now, written as a gzip D4RL file in
``datasets/data/`` and its checksum written into the card, so the cards load by name with no
build and no checkpoint. Full-size cards get their checksum with ``build_full=True`` (1M
MuJoCo steps each); without it ``datasets build`` builds them and prints the checksum to add.
The full-size replay card is always checksummed (it is read from the checkpoint, not simulated).
Reference scores are copied from the environment's ``NAME-random`` card.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shlex
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from offshift.atomic import atomic_path
from offshift.collect.common import versions
from offshift.collect.generate import generate
from offshift.data.cards import datasets_dir, find_card, load_card
from offshift.data.d4rl_io import save_d4rl
from offshift.errors import ConfigError, DatasetError

MEDIUM_BAND = (1 / 3, 1 / 2)
"""The medium policy's evaluation return as a fraction of the expert's."""
MEDIUM_FALLBACK = 5 / 12
"""Without a checkpoint in the band: the one whose return is nearest this fraction."""
BEHAVIOUR_NOISE = 0.1
"""Gaussian action noise of the medium/expert cards (TD3's exploration noise, sfujim/TD3 --expl_noise 0.1)."""
IMPERFECT = (0.3, 0.3)
"""(action_noise, random_action_prob) of BCQ's imperfect demonstrations."""
FULL_SIZE = 1_000_000
SMALL_SIZE = 10_000


@dataclass(frozen=True)
class Pick:
    """One checkpoint of the run chosen as a behaviour policy."""

    step: int
    mean_return: float
    return_std: float | None
    normalized_score: float | None
    eval_episodes: int | None
    checkpoint: Path
    wall_time_s: float | None


def _float(v: str) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def read_eval(run_dir: Path) -> list[dict[str, Any]]:
    """Policy 0's rows of ``RUN/eval.csv``: step, mean_return, std_return, normalized_score."""
    path = run_dir / "eval.csv"
    if not path.is_file():
        raise DatasetError(f"{path}: no evaluation log (is {run_dir} an `offshift online` output folder?)")
    rows = []
    with open(path, newline="") as f:
        for i, row in enumerate(csv.DictReader(f), start=2):
            try:
                if int(row.get("policy") or 0) != 0:
                    continue
                step = int(row["step"])
                mean = float(row["mean_return"])
            except (KeyError, TypeError, ValueError):
                raise DatasetError(f"{path}: line {i}: field 'step'/'mean_return' is missing or not a number") from None
            rows.append({"step": step, "mean_return": mean, "std_return": _float(row.get("std_return", "")),
                         "normalized_score": _float(row.get("normalized_score", ""))})
    if not rows:
        raise DatasetError(f"{path}: no evaluation rows")
    return rows


def _wall_times(run_dir: Path) -> dict[int, float]:
    path = run_dir / "log.csv"
    out: dict[int, float] = {}
    if path.is_file():
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                w = _float(row.get("wall_time_s", ""))
                if w is not None and row.get("env_steps"):
                    out[int(row["env_steps"])] = w
    return out


def _eval_episodes(run_dir: Path) -> int | None:
    for rec in sorted((run_dir / "records").glob("*.json")):
        try:
            n = json.loads(rec.read_text()).get("trainer_config", {}).get("eval_episodes")
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(n, int):
            return n
    return None


def pick_policies(run_dir: str | os.PathLike[str], *, expert_step: int | None = None,
                  medium_step: int | None = None) -> tuple[Pick, Pick]:
    """``(medium, expert)`` from the run's evaluations and checkpoints (rule: module docstring)."""
    from offshift.trainer import list_checkpoints

    run_dir = Path(run_dir)
    evaluated = read_eval(run_dir)
    ckpts = dict(list_checkpoints(run_dir))
    if not ckpts:
        raise DatasetError(f"{run_dir}: no checkpoints (train with --keep-checkpoints large enough to keep them)")
    rows = [r for r in evaluated if r["step"] in ckpts]
    if not rows:
        raise DatasetError(f"{run_dir}/eval.csv: no evaluated step has a checkpoint left in {run_dir}/checkpoints")
    by_step = {r["step"]: r for r in rows}
    walls = _wall_times(run_dir)
    episodes = _eval_episodes(run_dir)

    def pick(step: int, what: str) -> Pick:
        if step not in by_step:
            raise ConfigError(f"--{what}-step {step}: {run_dir} has no evaluated checkpoint at that step "
                              f"(have: {', '.join(str(s) for s in sorted(by_step))})")
        r = by_step[step]
        return Pick(step=step, mean_return=r["mean_return"], return_std=r["std_return"],
                    normalized_score=r["normalized_score"], eval_episodes=episodes, checkpoint=ckpts[step],
                    wall_time_s=walls.get(step))

    if expert_step is None:
        expert_step = max(rows, key=lambda r: (r["mean_return"], -r["step"]))["step"]
    expert = pick(expert_step, "expert")
    if medium_step is None:
        earlier = [r for r in rows if r["step"] < expert.step]
        if not earlier:
            raise DatasetError(f"{run_dir}: no evaluated checkpoint before the expert's (step {expert.step})")
        lo, hi = (f * expert.mean_return for f in MEDIUM_BAND)
        band = [r for r in earlier if lo <= r["mean_return"] <= hi]
        target = MEDIUM_FALLBACK * expert.mean_return
        closest = band[0] if band else min(earlier, key=lambda r: (abs(r["mean_return"] - target), r["step"]))
        medium_step = closest["step"]
    medium = pick(medium_step, "medium")
    if medium.step >= expert.step:
        raise ConfigError(f"medium step {medium.step} must come before expert step {expert.step}")
    return medium, expert


def train_command(run_dir: Path, run_as: str) -> str:
    """The command that trains the run, from its record, with ``--out`` = ``run_as`` (re-runnable)."""
    recs = sorted((run_dir / "records").glob("*.json"))
    if not recs:
        raise DatasetError(f"{run_dir}/records: no run record to read the training command from")
    try:
        command = json.loads(recs[0].read_text()).get("command")
    except (OSError, json.JSONDecodeError):
        raise DatasetError(f"{recs[0]}: unreadable run record") from None
    if not isinstance(command, str) or not command.strip():
        raise DatasetError(f"{recs[0]}: field 'command' is empty (the run was not started from the CLI); "
                           "pass --train-command")
    keep = []
    for tok in shlex.split(command):
        if tok == "--resume" or tok.startswith("--command-line="):
            continue
        keep.append(f"--out={run_as}" if tok.startswith("--out=") else tok)
    return shlex.join(keep)


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return f"{v:_}" if abs(v) >= 10_000 else str(v)
    if isinstance(v, float):
        return repr(v)
    return json.dumps(str(v))  # TOML basic strings accept JSON's escapes


def _table(d: dict[str, Any]) -> list[str]:
    return [f"{k} = {_toml(v)}" for k, v in d.items() if v is not None]


def _policy_info(pick: Pick, command: str, seed: int, checkpoint_ref: str, notes: str = "") -> dict[str, Any]:
    return {"command": command, "steps": pick.step, "seed": seed, "mean_return": round(pick.mean_return, 3),
            "return_std": None if pick.return_std is None else round(pick.return_std, 3),
            "eval_episodes": pick.eval_episodes,
            "normalized_score": None if pick.normalized_score is None else round(pick.normalized_score, 3),
            "checkpoint": checkpoint_ref,
            "wall_time_s": None if pick.wall_time_s is None else round(pick.wall_time_s, 1),
            "notes": notes or None}


@dataclass(frozen=True)
class CardText:
    name: str
    body: list[str]
    """The card's lines without ``checksum``/``[generated_with]``."""


def size_suffix(small: int) -> str:
    """The small variants' name suffix: ``-10k`` for 10,000 transitions."""
    return f"-{small // 1000}k" if small % 1000 == 0 else f"-{small}"


def suite_cards(name: str, run_dir: str | os.PathLike[str], medium: Pick, expert: Pick, *,
                datasets: Path, run_as: str, ship: bool, full: int = FULL_SIZE,
                small: int = SMALL_SIZE, command: str | None = None, notes: str = "") -> list[CardText]:
    """The twelve cards (text) of ``name``'s suite; ``run_as`` is the run folder relative to the project root."""
    run_dir = Path(run_dir)
    random_card = find_card(f"{name}-random", datasets)
    if random_card is None:
        raise DatasetError(f"{datasets}/{name}-random.toml: the suite copies its env_id and reference scores from it; "
                           "write that card first")
    env_id = random_card.env_id
    refs = {"ref_min_score": random_card.ref_min_score, "ref_max_score": random_card.ref_max_score,
            "ref_source": random_card.ref_source}
    command = command or train_command(run_dir, run_as)
    ck = {p.step: f"{run_as}/checkpoints/{p.checkpoint.name}" for p in (medium, expert)}
    info = {"medium": _policy_info(medium, command, 0, ck[medium.step], notes),
            "expert": _policy_info(expert, command, 0, ck[expert.step], notes)}
    pol = {k: f"policies/{name}-{k}.npz" for k in ("medium", "expert")}
    ret = {k: f"{p.mean_return:.0f}" for k, p in (("medium", medium), ("expert", expert))}
    cards: list[CardText] = []

    if not 0 < small < full:
        raise ConfigError(f"suite sizes: small ({small}) must be between 0 and full ({full})")

    def head(card: str, suffix: str) -> list[str]:
        return [f"# Dataset card: offshift datasets build {card}{suffix}",
                f"# Written by: offshift datasets suite (offshift/collect/suite.py) from the TD3 run {run_as}",
                *_table({"dataset_id": f"offshift/{card}{suffix}-v0", "env_id": env_id})]

    def common(card: str, suffix: str, shipped: bool) -> list[str]:
        return _table({"seed": 0, "observation_dtype": "float32", "reward_dtype": "float32", **refs,
                       "shipped": f"data/{card}{suffix}.hdf5" if shipped else None})

    for size in (full, small):
        is_small = size == small
        suffix = size_suffix(small) if is_small else ""
        shipped = is_small and ship
        # single-policy cards
        for kind, actor, noise, rprob, what in (
            ("medium", "medium", BEHAVIOUR_NOISE, 0.0,
             f"the medium TD3 actor (return {ret['medium']}, step {medium.step:,}) with Gaussian action noise "
             f"{BEHAVIOUR_NOISE}"),
            ("expert", "expert", BEHAVIOUR_NOISE, 0.0,
             f"the expert TD3 actor (return {ret['expert']}, step {expert.step:,}) with Gaussian action noise "
             f"{BEHAVIOUR_NOISE}"),
            ("imitate", "expert", 0.0, 0.0,
             f"the expert TD3 actor (return {ret['expert']}) acting without noise (BCQ's imitation setting)"),
            ("imperfect", "expert", IMPERFECT[0], IMPERFECT[1],
             f"the expert TD3 actor (return {ret['expert']}) with Gaussian noise {IMPERFECT[0]} and a uniformly random "
             f"action with probability {IMPERFECT[1]} (BCQ's imperfect demonstrations)"),
        ):
            card = f"{name}-{kind}"
            lines = head(card, suffix)
            lines += _table({"policy": pol[actor], "action_noise": noise, "random_action_prob": rprob,
                             "transitions": size})
            lines += common(card, suffix, shipped)
            lines.append(f"description = {_toml(f'{size:,} transitions of {what} on {env_id}')}")
            lines += ["", "[policy_info]", *_table(info[actor])]
            cards.append(CardText(card + suffix, lines))
        # medium-expert: two segments
        card = f"{name}-medium-expert"
        lines = head(card, suffix)
        half = size // 2 if is_small else size
        lines += common(card, suffix, shipped)
        description = (f"{2 * half:,} transitions on {env_id}: {half:,} generated as the medium card, then {half:,} "
                       "as the expert card (D4RL medium-expert)")
        lines.append(f"description = {_toml(description)}")
        for actor in ("medium", "expert"):
            lines += ["", "[[segments]]", *_table({"policy": pol[actor], "action_noise": BEHAVIOUR_NOISE,
                                                    "random_action_prob": 0.0, "transitions": half}),
                      "[segments.policy_info]", *_table(info[actor])]
        cards.append(CardText(card + suffix, lines))
        # medium-replay: the buffer of the medium checkpoint
        card = f"{name}-medium-replay"
        lines = head(card, suffix)
        lines += _table({"source": "replay", "run_checkpoint": f"../{ck[medium.step]}", "train_command": command,
                         "transitions": size if is_small else None,
                         "replay_select": "episodes" if is_small else "first"})
        lines += common(card, suffix, shipped)
        what = (f"a seeded subset of whole episodes, {size:,} transitions," if is_small else "every transition")
        description = (f"{what} of the replay buffer of TD3 on {env_id} up to the medium policy "
                       f"(step {medium.step:,}; D4RL medium-replay)")
        lines.append(f"description = {_toml(description)}")
        replay_notes = " ".join(filter(None, ["the run whose replay buffer this is, at the medium checkpoint.", notes]))
        lines += ["", "[policy_info]", *_table({**info["medium"], "notes": replay_notes})]
        cards.append(CardText(card + suffix, lines))
    return cards


def write_suite(run_dir: str | os.PathLike[str], name: str, *, datasets: str | os.PathLike[str] | None = None,
                run_as: str | None = None, expert_step: int | None = None, medium_step: int | None = None,
                ship: bool = True, build_full: bool = False, force: bool = False,
                full: int = FULL_SIZE, small: int = SMALL_SIZE, command: str | None = None, notes: str = "",
                log: Callable[[str], None] = print) -> tuple[Pick, Pick, list[Path]]:
    """Export the two actors, write the cards and (``ship``) the checksummed ``-10k`` files. Returns the cards."""
    from offshift.policies import export_actor

    run_dir = Path(run_dir)
    folder = Path(datasets) if datasets is not None else datasets_dir()
    run_as = run_as or f"runs/{run_dir.name}"
    medium, expert = pick_policies(run_dir, expert_step=expert_step, medium_step=medium_step)
    log(f"{name}: medium = step {medium.step} (return {medium.mean_return:.1f}), "
        f"expert = step {expert.step} (return {expert.mean_return:.1f})")
    cards = suite_cards(name, run_dir, medium, expert, datasets=folder, run_as=run_as, ship=ship,
                        full=full, small=small, command=command, notes=notes)
    targets = [folder / f"{c.name}.toml" for c in cards]
    if not force:
        for p in [*targets, *(folder / "policies" / f"{name}-{k}.npz" for k in ("medium", "expert"))]:
            if p.exists():
                raise ConfigError(f"{p} already exists; pass --force to replace the suite")
    (folder / "policies").mkdir(parents=True, exist_ok=True)
    for kind, pick in (("medium", medium), ("expert", expert)):
        export_actor(pick.checkpoint, folder / "policies" / f"{name}-{kind}.npz", force=True)
    tail_versions = ["", "[generated_with]", *_table(versions())]
    for c, path in zip(cards, targets):
        lines = list(c.body)
        is_small = c.name.endswith(size_suffix(small))
        replay = c.name.startswith(f"{name}-medium-replay")  # extraction is cheap: always checksummed
        if (is_small and ship) or (not is_small and (build_full or replay)):
            draft = path.with_name(f".{path.stem}.draft.toml")
            draft.write_text("\n".join(lines) + "\n")
            try:
                card = load_card(draft)
                checkpoint = None
                if card.source == "replay":
                    assert card.run_checkpoint is not None  # load_card requires it of a replay card
                    checkpoint = run_dir / "checkpoints" / Path(card.run_checkpoint).name
                data = generate(card, progress=False, checkpoint=checkpoint)
            finally:
                draft.unlink(missing_ok=True)
            checksum = data.checksum()
            if is_small and ship:
                save_d4rl(data, folder / "data" / f"{c.name}.hdf5", force=True, compression="gzip")
            rets = data.episode_returns()
            log(f"  {c.name}: {len(data)} transitions, {data.num_episodes} episodes, mean episode return "
                f"{float(rets.mean()):.1f}, {checksum}")
            body = "\n".join(lines)
            i = body.index("\n\n[") if "\n\n[" in body else len(body)
            lines = (body[:i] + f"\n\nchecksum = {_toml(checksum)}" + body[i:]).split("\n")
            lines += tail_versions
        with atomic_path(path, overwrite=True) as tmp:
            Path(tmp).write_text("\n".join(lines) + "\n")
        load_card(path)  # what was written must load
    return medium, expert, targets
