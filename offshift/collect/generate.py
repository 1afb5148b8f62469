"""Make a card's dataset (``generate``) and build it, checksum-verified, into the local Minari root.

A card (:mod:`offshift.data.cards`) says how its data is made: behaviour-policy rollouts
(``source = "generate"``, :mod:`offshift.collect.rollout`) or the replay buffer of an online
run (``source = "replay"``, :mod:`offshift.collect.replay`). :func:`build` is what
``offshift datasets build NAME`` runs.
"""

from __future__ import annotations

import os
from pathlib import Path

from offshift.collect.common import versions
from offshift.collect.replay import replay_transitions
from offshift.collect.rollout import rollout_transitions
from offshift.data.cards import DatasetCard
from offshift.data.d4rl_io import save_d4rl
from offshift.data.minari_layout import minari_root
from offshift.data.minari_write import save_minari
from offshift.data.transitions import Transitions
from offshift.errors import ConfigError, DatasetError


def generate(
    card: DatasetCard, *, progress: bool = True, checkpoint: str | os.PathLike[str] | None = None
) -> Transitions:
    """Make the card's data and return it (nothing is written).

    Generated cards roll out their behaviour policies (:func:`~offshift.collect.rollout.rollout_transitions`);
    replay cards read ``checkpoint`` (default: the card's ``run_checkpoint``), see
    :func:`~offshift.collect.replay.replay_transitions`.
    """
    if card.source == "replay":
        return replay_transitions(card, checkpoint=checkpoint)
    if checkpoint is not None:
        raise ConfigError(f"{card.path}: a checkpoint only applies to source = \"replay\" cards")
    return rollout_transitions(card, progress=progress)


def check_checksum(card: DatasetCard, data: Transitions) -> str:
    """Compare with the card; raise :class:`DatasetError` on a mismatch. Returns the checksum."""
    got = data.checksum()
    if card.checksum is not None and got != card.checksum:
        here = ", ".join(f"{k} {v}" for k, v in versions().items())
        made = ", ".join(f"{k} {v}" for k, v in dict(card.generated_with).items()) or "unknown versions"
        raise DatasetError(
            f"{card.path}: {'extracted' if card.source == 'replay' else 'generated'} data has checksum {got} but the "
            f"card expects {card.checksum} "
            f"(card made with {made}; here {here}); nothing was written"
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
