"""The Python API: ``import offshift`` is cheap, its names resolve, and the README's example runs."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import offshift

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "numpy", "gymnasium", "h5py", "minari", "matplotlib", "scipy")


def _python(code: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter that imports this checkout's offshift, one torch thread."""
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("OFFSHIFT_DATASETS_DIR", None)  # the shipped data, wherever this offshift finds it
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def readme_api_example() -> str:
    """The first ```python block of the README's "## Python API" section."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = re.search(r"^## Python API\n(.*?)(?=^## )", text, flags=re.M | re.S)
    assert section, "README.md has no '## Python API' section"
    block = re.search(r"^```python\n(.*?)^```", section.group(1), flags=re.M | re.S)
    assert block, "the README's Python API section has no ```python block"
    return block.group(1)


def test_readme_api_example_runs(tmp_path):
    code = readme_api_example()
    assert "import offshift" in code
    out = _python(code, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.splitlines()
    assert lines[0].startswith("zero-action policy: return ")
    assert [line.split()[:2] for line in lines[1:]] == [["bcq", "b=+0"], ["bcq", "b=+8"]]
    records = tmp_path / "runs" / "bcq" / "records"
    assert sorted(p.name for p in records.glob("*.json")) == ["00_b+0.json", "01_b+8.json"]


def test_import_offshift_loads_no_heavy_package(tmp_path):
    out = _python(f"import sys, offshift; print([m for m in {HEAVY!r} if m in sys.modules])", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_every_public_name_resolves_to_its_object():
    from offshift.data.io import load, save
    from offshift.errors import ConfigError, DatasetError, OffshiftError
    from offshift.offline import OfflineRunConfig, train_offline
    from offshift.online import OnlineRunConfig, train_online
    from offshift.records import RunRecord, load_records
    from offshift.trainer import TrainerConfig

    expected = {
        "load": load, "save": save, "train_offline": train_offline, "OfflineRunConfig": OfflineRunConfig,
        "TrainerConfig": TrainerConfig, "train_online": train_online, "OnlineRunConfig": OnlineRunConfig,
        "load_records": load_records, "RunRecord": RunRecord, "OffshiftError": OffshiftError,
        "ConfigError": ConfigError, "DatasetError": DatasetError,
    }
    for name, obj in expected.items():
        assert getattr(offshift, name) is obj, name
    assert set(offshift.__all__) == set(expected) | {"Transitions", "relabel", "evaluate"}
    for name in offshift.__all__:
        assert getattr(offshift, name) is not None
        assert name in dir(offshift)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        offshift.nope  # noqa: B018


def test_relabel_and_evaluate_are_their_modules_and_call_their_functions():
    import offshift.evaluate as evaluate_module
    import offshift.relabel as relabel_module
    from offshift.data.transitions import DatasetMeta, Transitions, episode_starts_from_flags

    assert offshift.relabel is sys.modules["offshift.relabel"] is relabel_module
    assert offshift.evaluate is sys.modules["offshift.evaluate"] is evaluate_module
    assert offshift.evaluate.EvalSpec is not None  # the module's other names stay reachable
    n = 5
    terminations, truncations = np.zeros(n, bool), np.arange(n) == n - 1
    data = Transitions.validated(
        observations=np.zeros((n, 2), np.float32), actions=np.zeros((n, 1), np.float32),
        rewards=np.arange(n, dtype=np.float32), next_observations=np.zeros((n, 2), np.float32),
        terminations=terminations, truncations=truncations,
        episode_starts=episode_starts_from_flags(terminations, truncations), meta=DatasetMeta(dataset_id="toy-v0"),
    )
    out = offshift.relabel(data, shift=8.0, scale=2.0)
    ref = offshift.relabel.relabel(data, shift=8.0, scale=2.0)
    np.testing.assert_array_equal(out.rewards, 2.0 * np.arange(n) + 8.0)
    np.testing.assert_array_equal(out.rewards, ref.rewards)
    import inspect

    assert list(inspect.signature(offshift.relabel).parameters) == ["data", "shift", "scale", "terminal_mode", "gamma"]
    with pytest.raises(AttributeError, match="set attributes on it"):
        offshift.relabel = lambda *a, **k: None


@pytest.mark.parametrize("first", ["package attribute", "submodule import"])
def test_callable_modules_survive_either_import_order(tmp_path, first):
    """The import system sets ``offshift.relabel`` to the submodule when something first imports it."""
    use = "assert offshift.relabel.__name__ == 'offshift.relabel' and callable(offshift.relabel)"
    submodule = "import offshift.relabel as r, offshift.evaluate as e; assert r.relabel and e.EvalSpec"
    steps = [use, submodule] if first == "package attribute" else [submodule, use]
    code = textwrap.dedent(f"""
        import sys, offshift
        {steps[0]}
        {steps[1]}
        assert offshift.relabel is sys.modules['offshift.relabel'] and callable(offshift.relabel)
        assert offshift.evaluate is sys.modules['offshift.evaluate'] and callable(offshift.evaluate)
        print('ok')
    """)
    out = _python(code, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "ok"
