"""Compatibility alias: dataset making moved to :mod:`offshift.collect` (above the trainer).

Only the behaviour-policy file format stays in the data layer, in
:mod:`offshift.data.npz_actor`; this module re-exports it for importers that still use the
old path (``offshift/policies.py``). Import from :mod:`offshift.data.npz_actor` instead; the
alias goes once nothing imports it.
"""

from __future__ import annotations

from offshift.data.npz_actor import NpzActor, save_actor_npz

__all__ = ["NpzActor", "save_actor_npz"]
