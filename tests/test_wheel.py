"""A normal (non-editable) install: the wheel carries every module and the shipped data, the
installed package finds that data, and its code version does not borrow another repository's
commit. ``.ci/run`` also installs the built wheel in a fresh virtualenv and runs the quickstart."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import offshift

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
DATA_PACKAGE = "offshift._datasets"


def _datasets_files() -> set[str]:
    """Files of datasets/ relative to it: git's list in a checkout (local scratch files aside)."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "datasets"], capture_output=True, text=True,
                             check=True)
        files = {line.removeprefix("datasets/") for line in out.stdout.splitlines() if line}
    except (OSError, subprocess.CalledProcessError):
        files = set()
    return files or {p.relative_to(ROOT / "datasets").as_posix() for p in (ROOT / "datasets").rglob("*") if p.is_file()}


def _package_folder(package: str) -> Path:
    """Where setuptools takes ``package`` from: offshift._datasets[.x.y] -> datasets[/x/y]."""
    assert package == DATA_PACKAGE or package.startswith(DATA_PACKAGE + ".")
    return ROOT / SETUPTOOLS["package-dir"][DATA_PACKAGE] / Path(*package.split(".")[2:])


def _matched_by_package_data() -> set[str]:
    """Files of datasets/ (relative to it) that some package-data pattern takes into the wheel."""
    datasets = _package_folder(DATA_PACKAGE)
    return {p.relative_to(datasets).as_posix()
            for package, patterns in SETUPTOOLS["package-data"].items() if package.startswith(DATA_PACKAGE)
            for pattern in patterns for p in _package_folder(package).glob(pattern) if p.is_file()}


def test_version_is_the_packages():
    assert PYPROJECT["project"]["version"] == offshift.__version__


def test_package_list_names_every_package_and_importable_data_folder():
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "offshift").rglob("__init__.py")}
    # a data folder whose path is a valid dotted name must be listed too (setuptools warns that
    # shipping it unlisted is deprecated); 'behaviour-runs' is not a name, so plain data
    folders = {Path(f).parent for f in _datasets_files()} - {Path(".")}
    data = {".".join((*DATA_PACKAGE.split("."), *d.parts)) for d in folders if all(p.isidentifier() for p in d.parts)}
    assert data >= {f"{DATA_PACKAGE}.data", f"{DATA_PACKAGE}.policies"}
    assert set(SETUPTOOLS["packages"]) == found | {DATA_PACKAGE} | data
    assert SETUPTOOLS["package-dir"] == {DATA_PACKAGE: "datasets"}


def test_package_data_covers_every_shipped_file():
    files = _datasets_files()
    assert any(f.endswith(".hdf5") for f in files) and any(f.endswith(".toml") for f in files)
    missing = sorted(files - _matched_by_package_data())
    assert not missing, f"files in datasets/ that the wheel would leave out (add a pattern to package-data): {missing}"


def test_every_card_names_files_that_ship():
    from offshift.data.cards import list_cards

    matched = _matched_by_package_data()
    cards = list_cards(ROOT / "datasets")
    assert cards
    for card in cards:
        for name in filter(None, (card.shipped, card.policy, *(s.policy for s in card.segments))):
            if name.endswith((".hdf5", ".npz")):
                assert Path(name).as_posix() in matched, f"{card.name}: {name} would not ship"


def _load_resources(package_dir: Path):
    spec = importlib.util.spec_from_file_location("_resources_copy", package_dir / "_resources.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_installed_copy_of_the_data_comes_before_a_checkout(tmp_path):
    site = tmp_path / "site-packages" / "offshift"
    site.mkdir(parents=True)
    shutil.copy(ROOT / "offshift" / "_resources.py", site)
    (tmp_path / "site-packages" / "datasets").mkdir()  # a stray folder beside it is not the data
    assert _load_resources(site).shipped_datasets_dir() == tmp_path / "site-packages" / "datasets"  # nothing installed
    (site / "_datasets").mkdir()
    assert _load_resources(site).shipped_datasets_dir() == site / "_datasets"
    # in this checkout: the top-level folder
    assert _load_resources(ROOT / "offshift").shipped_datasets_dir() == ROOT / "datasets"


def _git(cwd: Path, *args: str) -> str:
    cmd = ["git", "-C", str(cwd), "-c", "user.name=t", "-c", "user.email=t@example.invalid", "-c",
           "commit.gpgsign=false", *args]
    return subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip()


def _code_version_of_copy(site: Path) -> str:
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = "import offshift.records as r; c = r.code_version(); print(r.__file__, c.version, c.commit, c.dirty)"
    out = subprocess.run([sys.executable, "-c", code], cwd=site, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    path, *rest = out.stdout.split()
    assert Path(path).resolve().is_relative_to(site.resolve())  # the copy ran, not this checkout
    return " ".join(rest)


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_code_version_of_an_installed_copy_inside_another_repository(tmp_path):
    outer = tmp_path / "project"
    site = outer / ".venv" / "site-packages"
    shutil.copytree(ROOT / "offshift", site / "offshift", ignore=shutil.ignore_patterns("__pycache__"))
    _git(tmp_path, "init", "-q", str(outer))
    (outer / "notes.txt").write_text("x")
    _git(outer, "add", "notes.txt")
    _git(outer, "commit", "-q", "-m", "unrelated")
    assert _code_version_of_copy(site) == f"{offshift.__version__} None None"
    # the same copy as a checkout of its own: its commit and a clean tree
    repo = tmp_path / "checkout"
    shutil.copytree(site, repo)
    _git(tmp_path, "init", "-q", str(repo))
    _git(repo, "add", "offshift")
    _git(repo, "commit", "-q", "-m", "offshift")
    assert _code_version_of_copy(repo) == f"{offshift.__version__} {_git(repo, 'rev-parse', 'HEAD')} False"


def test_built_wheel_carries_modules_data_and_entry_point(tmp_path):
    """Build the wheel from a copy of the sources (no network: the installed setuptools)."""
    setuptools = pytest.importorskip("setuptools", reason="builds with the installed setuptools; .ci/run "
                                                          "builds the wheel too")
    needed = int(PYPROJECT["build-system"]["requires"][0].split(">=")[1].split(".")[0])
    if int(setuptools.__version__.split(".")[0]) < needed:
        pytest.skip(f"setuptools {setuptools.__version__} < {needed}; .ci/run builds the wheel with build isolation")
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    shutil.copytree(ROOT / "offshift", src / "offshift", ignore=ignore)
    shutil.copytree(ROOT / "datasets", src / "datasets", ignore=ignore)
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "dist"),
         str(src)],
        capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    log = out.stdout + out.stderr
    assert "is absent from the `packages` configuration" not in log, log[-3000:]
    assert "SetuptoolsDeprecationWarning" not in log, log[-3000:]
    (wheel,) = (tmp_path / "dist").glob("offshift-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "offshift").rglob("*.py")}
    assert not modules - names, sorted(modules - names)
    shipped = {f"offshift/_datasets/{f}" for f in _datasets_files()}
    assert not shipped - names, sorted(shipped - names)
    entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "offshift = offshift.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()
