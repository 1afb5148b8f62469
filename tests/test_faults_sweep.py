"""Fault injection, sweeps: lost run folders, killed parents, hostile specs and results folders.

Each test reproduces one case of the reliability issue (lost or hidden work, inputs that
are accepted but wrong) and checks the promise: one line naming file and field (exit 2),
or the sweep survives with nothing lost.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offshift.records import load_records
from offshift.sweep import load_spec, plan, sweep

from cli_helpers import assert_one_line_error, run_cli

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "datasets" / "data" / "pendulum-random-10k.hdf5"
TINY = ("[overrides.bcq]\nactor_hidden = [8, 8]\ncritic_hidden = [8, 8]\nvae_hidden = [8, 8]\nbatch_size = 8\n"
        "num_eval_actions = 2\nnum_sampled_actions = 2\n")


def write_spec(path: Path, *, seeds=(0,), shifts=(0.0,), steps=4, checkpoint_every=0, datasets=None, extra="") -> Path:
    ds = [str(DATA)] if datasets is None else datasets
    path.write_text(
        f'name = "f"\nkind = "offline"\ndatasets = {json.dumps(ds)}\nalgorithms = ["bcq"]\nshifts = {list(shifts)}\n'
        f'seeds = {list(seeds)}\npreset = "small"\n{extra}[budget]\nsteps = {steps}\n'
        'eval_every = 0\neval_episodes = 1\n'
        f"checkpoint_every = {checkpoint_every}\n{TINY}"
    )
    return path


# -- lost work -------------------------------------------------------------------------
def test_deleted_run_folder_is_trained_again_not_skipped(tmp_path, capsys):
    spec, res = write_spec(tmp_path / "s.toml", shifts=(0.0, 8.0)), tmp_path / "res"
    assert sweep(spec, res, progress=False)["completed"] == 1
    (job,) = (res / "runs").iterdir()
    shutil.rmtree(job)  # the index still says both runs are completed
    again = sweep(spec, res, progress=False)
    assert again["skipped"] == 0 and again["completed"] == 1 and len(again["stale"]) == 2
    assert "no valid completed record" in capsys.readouterr().err
    assert len([r for r in load_records([res / "runs"]) if r.status == "completed"]) == 2


def test_damaged_record_is_trained_again(tmp_path):
    spec, res = write_spec(tmp_path / "s.toml", shifts=(0.0, 8.0)), tmp_path / "res"
    sweep(spec, res, progress=False)
    rec = sorted(res.glob("runs/*/records/*.json"))[1]
    rec.write_text(rec.read_text()[:100])  # truncated
    jobs, skipped = plan(load_spec(spec), res)
    assert skipped == 1 and [j.labels for j in jobs] == [("+8",)]
    assert sweep(spec, res, progress=False)["completed"] == 1
    assert len(load_records([res / "runs"])) == 2  # the damaged file was rewritten, complete


def test_a_record_the_disk_cannot_read_is_never_set_aside(tmp_path, capsys, monkeypatch):
    """EIO on a record is not damage: the sweep stops with one line and leaves the file as it is."""
    from offshift import records as R

    spec, res = write_spec(tmp_path / "s.toml", shifts=(0.0, 8.0)), tmp_path / "res"
    sweep(spec, res, progress=False)
    victim = sorted(res.glob("runs/*/records/*.json"))[1]
    before = victim.read_bytes()
    real = Path.read_text

    def failing(self, *a, **kw):
        if self == victim:
            raise OSError(errno.EIO, "Input/output error")
        return real(self, *a, **kw)

    monkeypatch.setattr(R.Path, "read_text", failing)
    code, _, err = run_cli(["sweep", str(spec), "--results", str(res)], capsys)
    assert_one_line_error(code, err, "sweep", "cannot read the run record now (Input/output error)")
    assert victim.name in err
    monkeypatch.undo()
    assert victim.read_bytes() == before and not list(res.glob("runs/*/records/*.damaged"))


@pytest.mark.slow
def test_kill_9_of_a_two_worker_sweep_takes_its_workers_with_it(tmp_path):
    spec = write_spec(tmp_path / "s.toml", seeds=(0, 1, 2, 3), steps=3000, checkpoint_every=20)
    res = tmp_path / "res"
    proc = subprocess.Popen([sys.executable, "-m", "offshift", "sweep", str(spec), "--results", str(res), "--workers",
                             "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and len(list(res.glob("runs/*/.lock"))) < 2:
        time.sleep(0.2)
    locks = list(res.glob("runs/*/.lock"))
    assert len(locks) == 2, "two workers never started"
    pids = [json.loads(p.read_text())["pid"] for p in locks]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids), "workers outlived the killed sweep"
    started = set(res.glob("runs/*"))
    time.sleep(1.5)
    assert set(res.glob("runs/*")) == started  # no queued job started after the kill


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (dead, not yet reaped) counts as dead
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_worker_init_ties_a_process_to_its_parent(tmp_path):
    """A process that ran the pool's initializer dies when its parent is killed (fast, no training)."""
    pidfile = tmp_path / "grandchild.pid"
    grandchild_py = tmp_path / "grandchild.py"
    grandchild_py.write_text(
        "import os, sys, time\nfrom offshift.sweep import _worker_init\n_worker_init(int(sys.argv[1]))\n"
        f"open({str(pidfile)!r}, 'w').write(str(os.getpid()))\ntime.sleep(60)\n"
    )
    child_py = tmp_path / "child.py"
    child_py.write_text(
        "import os, subprocess, sys, time\n"
        f"subprocess.Popen([sys.executable, {str(grandchild_py)!r}, str(os.getpid())])\ntime.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, str(child_py)])
    deadline = time.time() + 60
    while time.time() < deadline and not pidfile.exists() and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.1)
    grandchild = int(pidfile.read_text())
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 5
    while time.time() < deadline and _alive(grandchild):
        time.sleep(0.05)
    assert not _alive(grandchild)


# -- results folders that cannot be written ---------------------------------------------
@pytest.mark.parametrize("code_", [errno.EROFS, errno.EACCES, errno.ENOSPC])
def test_unwritable_results_folder_is_one_line(tmp_path, capsys, monkeypatch, code_):
    import builtins

    import offshift.atomic

    res = tmp_path / "res"

    def refusing_open(file, mode="r", *a, **kw):
        if "w" in mode and str(file).startswith(str(res)):
            raise OSError(code_, os.strerror(code_), str(file))
        return builtins.open(file, mode, *a, **kw)

    monkeypatch.setattr(offshift.atomic, "open", refusing_open, raising=False)
    code, _, err = run_cli(["sweep", str(write_spec(tmp_path / "s.toml")), "--results", str(res)], capsys)
    assert_one_line_error(code, err, "sweep", os.strerror(code_))
    assert "--results" in err and not (res / "runs").exists()


def test_results_naming_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "res.txt"
    f.write_text("x")
    code, _, err = run_cli(["sweep", str(write_spec(tmp_path / "s.toml")), "--results", str(f)], capsys)
    assert_one_line_error(code, err, "sweep", "is a file, expected a results folder")


# -- specs that are accepted but wrong --------------------------------------------------
@pytest.mark.parametrize("field, values, match", [
    ("seeds", "[0, 0]", "seeds lists 0 twice"),
    ("shifts", "[-0.0, 0.0]", "shifts lists -0.0 and 0.0, the same value"),
    ("shifts", "[0, 0.0]", "shifts lists 0 and 0.0, the same value"),
])
def test_duplicate_spec_values_are_refused(tmp_path, capsys, field, values, match):
    spec = write_spec(tmp_path / "s.toml")
    text = spec.read_text()
    text = "\n".join(f"{field} = {values}" if line.startswith(f"{field} =") else line for line in text.splitlines())
    spec.write_text(text)
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res")], capsys)
    assert_one_line_error(code, err, "sweep", match)
    assert "s.toml" in err


def test_huge_spec_is_refused_before_expansion(tmp_path, capsys):
    spec = write_spec(tmp_path / "s.toml", seeds=range(2000), shifts=[float(b) for b in range(2000)])  # 4 million runs
    t0 = time.perf_counter()
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res"), "--dry-run"], capsys)
    assert time.perf_counter() - t0 < 5
    assert_one_line_error(code, err, "sweep", "expands to 4,000,000 runs, more than the limit of 5,000")
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res"), "--dry-run", "--max-runs", "10"],
                           capsys)
    assert_one_line_error(code, err, "sweep", "limit of 10")
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res"), "--max-runs", "0"], capsys)
    assert_one_line_error(code, err, "sweep", "--max-runs")


def test_unknown_dataset_fails_before_the_first_job(tmp_path, capsys):
    spec = write_spec(tmp_path / "s.toml", datasets=[str(DATA), "no_such_card"])
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res")], capsys)
    assert_one_line_error(code, err, "sweep", "datasets: 'no_such_card' is not a file")
    assert not (tmp_path / "res" / "runs").exists()


def test_bad_override_fails_before_the_first_job(tmp_path, capsys):
    spec = write_spec(tmp_path / "s.toml")
    spec.write_text(spec.read_text() + 'actor_lr = "abc"\n')
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res")], capsys)
    assert_one_line_error(code, err, "sweep", "overrides.bcq")
    assert "actor_lr" in err and not (tmp_path / "res" / "runs").exists()


def test_online_spec_with_an_unknown_env_fails_before_the_first_job(tmp_path, capsys):
    spec = tmp_path / "on.toml"
    spec.write_text('kind = "online"\nenvs = ["NoSuchEnv-v9"]\narms = [{label = "DQN", algo = "dqn"}]\nseeds = [0]\n'
                    "[budget]\nsteps = 5\n")
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res")], capsys)
    assert_one_line_error(code, err, "sweep", "envs: unknown environment id 'NoSuchEnv-v9'")


@pytest.mark.parametrize("kind", ["latin1", "folder", "nested"])
def test_unreadable_spec_is_one_line(tmp_path, capsys, kind):
    spec = tmp_path / "s.toml"
    if kind == "latin1":
        spec.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
        match = "not UTF-8 text"
    elif kind == "folder":
        spec.mkdir()
        match = "is a folder, not a sweep spec"
    else:
        spec.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
        match = "s.toml"
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res")], capsys)
    assert_one_line_error(code, err, "sweep", match)


def test_hostile_index_entries_do_not_crash_the_plan(tmp_path):
    spec, res = write_spec(tmp_path / "s.toml"), tmp_path / "res"
    (job,) = plan(load_spec(spec), res)[0]
    (res / "index").mkdir(parents=True)
    for i, text in enumerate(['[1, 2]', '{"status": "completed", "record": "../../etc"}', "\xff\xfe", "{" * 10000]):
        (res / "index" / f"{job.run_keys[0]}.idx").write_text(text, encoding="latin-1")
        jobs, skipped = plan(load_spec(spec), res)
        assert skipped == 0 and len(jobs) == 1, i
