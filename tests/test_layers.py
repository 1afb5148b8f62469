"""Floors that run one way: the data layer imports nothing above it, no import cycle exists, and
the loop (trainer.py) imports neither run that drives it (offline.py, online.py) nor a command.

The rules and the graph come from ``scripts/import_graph.py`` (ast, every import, module and
function level). Cycles count function-level imports too: the one cycle the package had,
``data/cards.py`` <-> ``data/minari_io.py``, was function-level on both sides. The last tests
plant each kind of violation in a throw-away package, so these guards are known to fail when
their property breaks.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "import_graph.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("import_graph", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["import_graph"] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


ig = _load_script()


def _describe(edges) -> str:
    return "; ".join(f"{e.source} -> {e.target} (line {e.line}{', in a function' if e.function_level else ''})"
                     for e in edges)


def test_data_layer_imports_nothing_above_it():
    _, edges = ig.collect(ROOT / "offshift")
    bad = ig.layer_violations(edges)
    assert not bad, f"the data layer (or the basement below it) imports above itself: {_describe(bad)}"
    # and it does reach what it may: the rule is not vacuous
    assert any(ig.in_data(e.source) and e.target == "offshift.errors" for e in edges)


def test_no_import_cycle_module_or_function_level():
    _, edges = ig.collect(ROOT / "offshift")
    assert ig.cycles(ig.graph(edges, module_level_only=True)) == []
    assert ig.cycles(ig.graph(edges, module_level_only=False)) == []


def test_dataset_making_sits_above_the_trainer():
    """Only the floors above collect/ (DESIGN.md: commands, sweep, leaderboard) may import it."""
    files, edges = ig.collect(ROOT / "offshift")
    assert {"offshift.collect.generate", "offshift.collect.replay", "offshift.collect.suite"} <= set(files)
    above = ("offshift.collect", "offshift.commands", "offshift.sweep", "offshift.leaderboard", "offshift.cli")
    below = sorted({e.source for e in edges
                    if e.target.startswith("offshift.collect") and not e.source.startswith(above)})
    assert not below, f"modules below collect/ import it: {below}"


TRAINER = "offshift.trainer"
ABOVE_THE_TRAINER = ("offshift.offline", "offshift.online", "offshift.commands")
"""The runs that hand their pieces to the loop, and the CLI above them (DESIGN.md's floors)."""


def _under(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def trainer_violations(edges) -> list:
    """The loop importing a run (offline, online) or a command, at module or function level."""
    return [e for e in edges if e.source == TRAINER and any(_under(e.target, a) for a in ABOVE_THE_TRAINER)]


def test_the_trainer_imports_no_run_and_no_command():
    """The one loop stands below the two runs that drive it: offline.py and online.py import
    trainer.py, never the other way round, and neither does it reach a command."""
    files, edges = ig.collect(ROOT / "offshift")
    assert {TRAINER, "offshift.offline", "offshift.online"} <= set(files)
    bad = trainer_violations(edges)
    assert not bad, f"offshift/trainer.py imports above itself: {_describe(bad)}"
    # and the runs do stand on it: the rule is not vacuous
    assert {e.source for e in edges if e.target == TRAINER} >= {"offshift.offline", "offshift.online"}


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "offshift"
    for rel, text in {"__init__.py": "", "data/__init__.py": "", **files}.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return root


def test_planted_upward_imports_are_found(tmp_path):
    root = _package(tmp_path, {
        "train.py": "X = 1\n",
        "online.py": "Y = 1\n",
        "errors.py": "",
        "data/a.py": """
            from typing import TYPE_CHECKING
            from offshift.errors import Err          # the basement: allowed
            from offshift.data import b               # the data layer: allowed
            if TYPE_CHECKING:
                from offshift.train import X          # never runs: not an import
            def f():
                from offshift.train import X          # function level: counts
            """,
        "data/b.py": "from ..online import Y\n",      # relative, module level
    })
    _, edges = ig.collect(root)
    bad = sorted((e.source, e.target, e.function_level) for e in ig.layer_violations(edges))
    assert bad == [("offshift.data.a", "offshift.train", True), ("offshift.data.b", "offshift.online", False)]


def test_planted_cycles_are_found(tmp_path):
    root = _package(tmp_path, {
        "p.py": "import offshift.q\n",
        "q.py": "from offshift import p\n",            # module-level cycle p <-> q
        "data/c.py": "def f():\n    from offshift.data.d import g\n",
        "data/d.py": "def g():\n    from offshift.data import c\n",  # function-level cycle c <-> d
    })
    _, edges = ig.collect(root)
    assert ig.cycles(ig.graph(edges, module_level_only=True)) == [["offshift.p", "offshift.q"]]
    assert ig.cycles(ig.graph(edges, module_level_only=False)) == [
        ["offshift.data.c", "offshift.data.d"], ["offshift.p", "offshift.q"]]


@pytest.mark.parametrize("planted, code", [(False, 0), (True, 1)])
def test_script_check_exit_status(tmp_path, planted, code):
    root = _package(tmp_path,
                    {"train.py": "", "data/a.py": "import offshift.train\n" if planted else "import offshift.data\n"})
    out = subprocess.run([sys.executable, str(SCRIPT), "--root", str(root), "--check"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == code, out.stdout + out.stderr
    assert ("offshift.data.a -> offshift.train" in out.stdout) == planted


def test_planted_trainer_imports_are_found(tmp_path):
    root = _package(tmp_path, {
        "trainer.py": """
            import offshift.evaluate                  # below the loop: allowed
            from offshift.online import Y             # module level
            def f():
                from offshift.commands import train   # function level: counts
            """,
        "offline.py": "from offshift.trainer import T\n",    # a run on the loop: allowed
        "online.py": "from offshift import trainer\nY = 1\n",
        "evaluate.py": "",
        "commands/__init__.py": "",
        "commands/train.py": "from offshift.offline import run\n",  # a command on a run: allowed
    })
    _, edges = ig.collect(root)
    bad = sorted((e.source, e.target, e.function_level) for e in trainer_violations(edges))
    assert bad == [("offshift.trainer", "offshift.commands.train", True),
                   ("offshift.trainer", "offshift.online", False)]
