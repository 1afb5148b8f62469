"""Loaders, savers and generation for offline datasets; all speak :class:`Transitions`."""

from offshift.data.transitions import DatasetMeta, Transitions

__all__ = ["DatasetMeta", "Transitions"]
