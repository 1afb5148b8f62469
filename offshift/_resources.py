"""Where the shipped data lives: the cards, 10k-transition files and behaviour policies.

The repository keeps them in the top-level ``datasets/`` folder. A wheel carries that folder
as package data, mapped at build time to ``offshift/_datasets`` (``[tool.setuptools]`` in
pyproject.toml), so a normal ``pip install .`` finds its cards without a checkout. In a
checkout (an editable install, or the tests run from the repository) ``offshift/_datasets``
does not exist and the folder is found at the repository root.

No imports beyond the standard library: the data layer (the ground floor) calls this.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DATA = "_datasets"
"""Name of the folder inside the installed ``offshift`` package that holds ``datasets/``."""


def shipped_datasets_dir() -> Path:
    """The shipped ``datasets/`` folder: the installed package's copy first, then the checkout's.

    The checkout's folder is returned even when it does not exist, so that an error names the
    place that was looked at.
    """
    package = Path(__file__).resolve().parent
    installed = package / PACKAGE_DATA
    if installed.is_dir():
        return installed
    return package.parent / "datasets"
