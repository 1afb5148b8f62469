"""The ground floor: dataset formats and cards; all speak :class:`Transitions`.

``load(source)`` takes a D4RL-style ``.hdf5`` file, a Minari dataset folder, a dataset
card name or a Minari id; ``save(data, dest)`` writes a ``.hdf5`` file or a Minari id.
Heavy dependencies (h5py, minari, pyarrow, gymnasium) are imported when first used.

Nothing here imports anything above it (``tests/test_layers.py``): making a card's data --
behaviour rollouts, replay datasets, suites -- is :mod:`offshift.collect`, a floor above the
trainer.
"""

from offshift.data.io import load, save
from offshift.data.transitions import DatasetMeta, Transitions

__all__ = ["DatasetMeta", "Transitions", "load", "save"]
