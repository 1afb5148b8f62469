"""Exception types users can act on. The CLI maps each to exit status 2 and one line."""

from __future__ import annotations


class OffshiftError(Exception):
    """Base class of every expected error (bad data, bad config, bad checkpoint)."""


class DatasetError(OffshiftError):
    """A dataset is missing, unreadable, or violates the Transitions contract."""


class ConfigError(OffshiftError, ValueError):
    """A configuration field or CLI argument has an invalid value."""


class CheckpointError(OffshiftError):
    """A checkpoint is missing, corrupt, or belongs to another configuration."""


class TrainingError(OffshiftError):
    """Training stopped for a reason the user must see (e.g. non-finite loss)."""
