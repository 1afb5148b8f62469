"""Sweeps: expansion and keys, skip-if-done, resume after a killed worker, concurrency, Ray."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offshift.records import load_records
from offshift.sweep import expand, load_spec, plan, run_key, sweep

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "datasets" / "data" / "pendulum-random-10k.hdf5"


def write_spec(path: Path, *, seeds=(0,), shifts=(0.0, 8.0), steps=20, checkpoint_every=10) -> Path:
    path.write_text(
        f"""
name = "tiny"
kind = "offline"
datasets = ["{DATA}"]
algorithms = ["bcq"]
shifts = {list(shifts)}
terminal_modes = ["plain"]
seeds = {list(seeds)}
preset = "small"
[budget]
steps = {steps}
eval_every = {steps}
eval_episodes = 1
checkpoint_every = {checkpoint_every}
"""
    )
    return path


def numbers(results: Path) -> dict:
    return {(r.shift, r.seed): r.numbers()["final"]
            for r in load_records([results / "runs"]) if r.status == "completed"}


def test_expand_and_keys(tmp_path):
    spec = load_spec(write_spec(tmp_path / "s.toml", seeds=(0, 1), shifts=(0.0, 1.0, 8.0)))
    runs = expand(spec)
    assert len(runs) == 6
    keys = [run_key(r) for r in runs]
    assert len(set(keys)) == 6
    assert keys == [run_key(r) for r in expand(load_spec(tmp_path / "s.toml"))]  # stable
    jobs, skipped = plan(spec, tmp_path / "res")
    assert skipped == 0 and len(jobs) == 2  # one batched job per seed
    assert sorted(len(j.run_keys) for j in jobs) == [3, 3]


def test_bad_spec_is_a_config_error(tmp_path):
    from offshift.errors import ConfigError

    p = tmp_path / "bad.toml"
    p.write_text('kind = "offline"\nseeds = [0]\ndatasets = ["x"]\nalgorithms = ["bcq"]\nbogus = 1\n'
                 '[budget]\nsteps = 1\n')
    with pytest.raises(ConfigError, match="bad.toml: unknown field 'bogus'"):
        load_spec(p)


def test_skip_done_and_added_seed(tmp_path):
    res = tmp_path / "res"
    spec = write_spec(tmp_path / "s.toml", seeds=(0,))
    first = sweep(spec, res, progress=False)
    assert first["completed"] == 1 and first["skipped"] == 0
    again = sweep(spec, res, progress=False)
    assert again["jobs"] == 0 and again["skipped"] == 2
    write_spec(spec, seeds=(0, 1))
    more = sweep(spec, res, progress=False)
    assert more["skipped"] == 2 and more["jobs"] == 1 and more["completed"] == 1
    write_spec(spec, seeds=(0, 1), shifts=(0.0, 8.0, -8.0))  # an added shift: only it runs, batched per seed
    shift_added = sweep(spec, res, progress=False)
    assert shift_added["skipped"] == 4 and shift_added["jobs"] == 2
    assert all(len(r["job"]) == 16 for r in shift_added["results"])
    recs = [r for r in load_records([res / "runs"]) if r.status == "completed"]
    assert sorted((r.seed, r.shift) for r in recs) == sorted((s, b) for s in (0, 1) for b in (0.0, 8.0, -8.0))


def _run_cli(spec: Path, res: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "offshift", "sweep", str(spec), "--results", str(res)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )


def test_resume_after_killed_worker(tmp_path):
    spec = write_spec(tmp_path / "s.toml", steps=300, checkpoint_every=50)
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = _run_cli(spec, killed)
    deadline = time.time() + 120
    while time.time() < deadline and not list(killed.glob("runs/*/checkpoints/step_*.pt")):
        time.sleep(0.2)
    assert list(killed.glob("runs/*/checkpoints/step_*.pt")), "no checkpoint appeared"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not list(killed.glob("index/*.idx"))  # nothing was marked done
    resumed = sweep(spec, killed, progress=False)  # the stale lock of the killed process is taken over
    assert resumed["completed"] == 1
    sweep(spec, clean, progress=False)
    assert numbers(killed) == numbers(clean) and len(numbers(clean)) == 2


def test_concurrent_sweeps_share_a_folder(tmp_path):
    spec = write_spec(tmp_path / "s.toml", seeds=(0, 1, 2), steps=40)
    res = tmp_path / "res"
    a, b = _run_cli(spec, res), _run_cli(spec, res)
    outs = [p.communicate(timeout=300) for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, outs
    trained = sum(int(o.split(" completed")[0].split()[-1]) for o, _ in outs)
    assert trained == 3  # every job trained exactly once between the two sweeps
    idx = [json.loads(p.read_text()) for p in (res / "index").glob("*.idx")]
    assert len(idx) == 6 and {i["status"] for i in idx} == {"completed"}
    for log in res.glob("runs/*/log.csv"):
        steps = [line.split(",")[0] for line in log.read_text().splitlines()[1:]]
        assert len(steps) == len(set(steps))  # no job's log was written by two processes


def test_ray_executor_matches_local(tmp_path):
    pytest.importorskip("ray")
    spec = write_spec(tmp_path / "s.toml", seeds=(0, 1), steps=20)
    local, ray_res = tmp_path / "local", tmp_path / "ray"
    sweep(spec, local, progress=False)
    out = sweep(spec, ray_res, executor="ray", progress=False)
    assert out["completed"] == 2
    assert numbers(local) == numbers(ray_res) and len(numbers(local)) == 4


OFFLINE_HEAD = 'kind = "offline"\ndatasets = ["x"]\nalgorithms = ["bcq"]\n'
ONLINE_HEAD = 'kind = "online"\nenvs = ["MountainCar-v0"]\narms = [{label = "DQN", algo = "dqn"}]\n'


BAD_SPECS = [
    (OFFLINE_HEAD + 'seeds = [0]\nshifts = ["a"]\n[budget]\nsteps = 5\n', "shifts"),
    (OFFLINE_HEAD + 'seeds = ["a"]\n[budget]\nsteps = 5\n', "seeds"),
    (OFFLINE_HEAD + 'seeds = [-1]\n[budget]\nsteps = 5\n', "seeds"),
    (OFFLINE_HEAD + 'seeds = 0\n[budget]\nsteps = 5\n', "seeds must be a list"),
    ('kind = "offline"\ndatasets = "hopper"\nalgorithms = ["bcq"]\nseeds = [0]\n[budget]\nsteps = 5\n',
     "datasets must be a list"),
    (OFFLINE_HEAD + 'seeds = [0]\noverrides = 3\n[budget]\nsteps = 5\n', "overrides"),
    (OFFLINE_HEAD + 'seeds = [0]\n[overrides]\nbcq = 3\n[budget]\nsteps = 5\n', "overrides"),
    (OFFLINE_HEAD + 'seeds = [0]\nbudget = 5\n', "budget"),
    (OFFLINE_HEAD + 'seeds = [0]\n[budget]\nsteps = "a"\n', "budget.steps"),
    (OFFLINE_HEAD + 'seeds = [0]\nterminal_modes = ["sticky"]\n[budget]\nsteps = 5\n', "terminal_modes"),
    (OFFLINE_HEAD + 'seeds = [0]\nscales = [0]\n[budget]\nsteps = 5\n', "scales"),
    (OFFLINE_HEAD + 'seeds = [0]\ngamma = 1.5\n[budget]\nsteps = 5\n', "gamma"),
    (OFFLINE_HEAD + 'seeds = [0]\nenvs = ["Hopper-v5"]\n[budget]\nsteps = 5\n', "'envs' applies to online"),
    (ONLINE_HEAD + 'seeds = [0]\nshifts = [0, 1]\n[budget]\nsteps = 5\n', "'shifts' applies to offline"),
    (ONLINE_HEAD + 'seeds = [0]\nterminal_modes = ["absorbing"]\n[budget]\nsteps = 5\n', "applies to offline"),
    (ONLINE_HEAD.replace('"dqn"', '"sac"') + 'seeds = [0]\n[budget]\nsteps = 5\n', "arms: algo"),
    (OFFLINE_HEAD.replace('"bcq"', '"td3"') + 'seeds = [0]\n[budget]\nsteps = 5\n', "algorithms"),
]


@pytest.mark.parametrize("text, match", BAD_SPECS, ids=[f"{i}-{m}" for i, (_, m) in enumerate(BAD_SPECS)])
def test_bad_spec_values_are_config_errors(tmp_path, capsys, text, match):
    from offshift.errors import ConfigError

    from cli_helpers import assert_one_line_error, run_cli

    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="bad.toml: ") as exc:
        load_spec(p)
    assert match in str(exc.value)
    code, _, err = run_cli(["sweep", str(p), "--results", str(tmp_path / "res"), "--dry-run"], capsys)
    assert_one_line_error(code, err, "sweep", match)


def test_cli_address_without_ray_executor_is_refused(tmp_path, capsys):
    from cli_helpers import assert_one_line_error, run_cli

    spec = write_spec(tmp_path / "s.toml")
    code, _, err = run_cli(["sweep", str(spec), "--results", str(tmp_path / "res"), "--address", "ray://h:10001",
                            "--dry-run"], capsys)
    assert_one_line_error(code, err, "sweep", "--executor ray")


def test_plan_is_seed_major(tmp_path):
    """Every cell gets seed 0 before any cell gets seed 1, so a cut-short sweep stays balanced."""
    spec_path = tmp_path / "s.toml"
    write_spec(spec_path, seeds=(0, 1, 2))
    text = spec_path.read_text().replace('terminal_modes = ["plain"]', 'terminal_modes = ["plain", "absorbing"]')
    spec_path.write_text(text)
    jobs, _ = plan(load_spec(spec_path), tmp_path / "res")
    assert len(jobs) == 3  # both terminal modes are members of one process per seed
    assert [j.params["trainer"]["seed"] for j in jobs] == [0, 1, 2]
    n = len(jobs[0].params["shifts"]) // 2
    assert [j.params["terminal_mode"] for j in jobs] == [["plain"] * n + ["absorbing"] * n] * 3
    assert all(len(j.run_keys) == 2 * n for j in jobs)


def test_only_selects_a_slice_with_the_full_sweeps_keys(tmp_path):
    from offshift.sweep import parse_only

    spec = load_spec(write_spec(tmp_path / "s.toml", seeds=(0, 1, 2), shifts=(0.0, 1.0, 8.0)))
    full, _ = plan(spec, tmp_path / "res")
    jobs, _ = plan(spec, tmp_path / "res", parse_only(["seed=1,2", "shift=8"]))
    assert [j.params["trainer"]["seed"] for j in jobs] == [1, 2]
    assert [j.params["shifts"] for j in jobs] == [[8.0], [8.0]]
    full_keys = {k for j in full for k in j.run_keys}
    assert {k for j in jobs for k in j.run_keys} <= full_keys  # a slice of the same sweep
    online = tmp_path / "on.toml"
    online.write_text(ONLINE_HEAD.replace('"dqn"}]', '"dqn"}, {label = "DQN -0.5", algo = "dqn", overrides = '
                                                     '{shift = -0.5}}]')
                      + 'seeds = [0, 1]\n[budget]\nsteps = 5\n')
    picked, _ = plan(load_spec(online), tmp_path / "res", parse_only(["label=DQN -0.5", "env=MountainCar-v0"]))
    assert len(picked) == 2 and all(j.labels == ("DQN -0.5",) for j in picked)


@pytest.mark.parametrize("only, match", [(["colour=red"], "unknown field 'colour'"), (["seed"], "FIELD=VALUE"),
                                         (["seed=7"], "seed=7: no run of spec 'tiny'")])
def test_only_bad_values_are_usage_errors(tmp_path, capsys, only, match):
    from cli_helpers import assert_one_line_error, run_cli

    spec = write_spec(tmp_path / "s.toml")
    args = ["sweep", str(spec), "--results", str(tmp_path / "res"), "--dry-run"]
    for item in only:
        args += ["--only", item]
    code, _, err = run_cli(args, capsys)
    assert_one_line_error(code, err, "sweep", match)


def test_without_a_terminal_each_finished_job_prints_a_progress_line(tmp_path, capsys):
    from offshift.sweep import progress_line

    spec = write_spec(tmp_path / "s.toml", seeds=(0, 1))
    out = sweep(spec, tmp_path / "res")  # progress left to auto: stderr is not a terminal under capsys
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("sweep tiny: job")]
    assert out["completed"] == 2 and len(lines) == 2
    assert "completed [1/2 jobs: 1 done, 0 failed" in lines[0] and "ETA" in lines[0]
    assert "[2/2 jobs: 2 done, 0 failed" in lines[1] and "ETA" not in lines[1]
    line = progress_line("x", {"job": "k", "status": "failed"}, {"completed": 1, "failed": 1}, 6, 120.0)
    assert line == "sweep x: job k failed [2/6 jobs: 1 done, 1 failed, 0 held elsewhere; elapsed 2m00s, ETA 4m00s]"
    sweep(spec, tmp_path / "res2", progress=False)  # asked to be quiet: no lines
    assert "sweep tiny: job" not in capsys.readouterr().err


def test_a_full_disk_stops_the_sweep_with_one_line(tmp_path, capsys, monkeypatch):
    """ENOSPC while writing a checkpoint stops the sweep (exit 2, one line) instead of failing job after job."""
    import builtins
    import errno

    import offshift.trainer

    from cli_helpers import assert_one_line_error, run_cli

    calls = []

    def full_disk_open(file, mode="r", *args, **kwargs):
        if str(file).endswith(".pt") and "w" in mode:
            calls.append(file)
            raise OSError(errno.ENOSPC, "No space left on device", str(file))
        return builtins.open(file, mode, *args, **kwargs)

    monkeypatch.setattr(offshift.trainer, "open", full_disk_open, raising=False)
    spec = write_spec(tmp_path / "s.toml", seeds=(0, 1, 2))
    res = tmp_path / "res"
    code, _, err = run_cli(["sweep", str(spec), "--results", str(res)], capsys)
    assert_one_line_error(code, err, "sweep", match="no space left on the device holding")
    assert len(calls) == 1  # the first checkpoint of the first job; the other two jobs never started
    assert not list((res / "index").glob("*.idx"))  # nothing recorded as a failed run
    monkeypatch.undo()
    out = sweep(spec, res, progress=False)  # space freed: the same sweep runs everything
    assert out["completed"] == 3 and out["skipped"] == 0


# -- a worker that dies ------------------------------------------------------------------
def _seed_of(job) -> int:
    return int(job["params"]["trainer"]["seed"])


def _die_once(job, results, threads, command):
    """A job runner whose worker is killed (SIGKILL, as the OOM killer does) the first time seed 1 runs."""
    marker = Path(results) / f"died-{_seed_of(job)}"
    if _seed_of(job) == 1 and not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return {"job": str(_seed_of(job)), "status": "completed"}


def _always_die(job, results, threads, command):
    """Seed 0 kills its worker every time, soon after it starts; the others take a while, so
    they are running beside it when the pool breaks."""
    if _seed_of(job) == 0:
        time.sleep(0.3)
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(1.0)
    return {"job": str(_seed_of(job)), "status": "completed"}


def test_a_killed_worker_restarts_the_pool_and_the_sweep_goes_on(tmp_path, capsys):
    import offshift.sweep as sw

    jobs, _ = plan(load_spec(write_spec(tmp_path / "s.toml", seeds=(0, 1, 2))), tmp_path / "res")
    (tmp_path / "res").mkdir()
    seen = []
    out = sw.run_local(jobs, str(tmp_path / "res"), workers=2, runner=_die_once, on_result=seen.append)
    assert sorted(r["job"] for r in out) == ["0", "1", "2"] and all(r["status"] == "completed" for r in out)
    assert seen == out and "a worker process died" in capsys.readouterr().err


def test_a_job_that_always_kills_its_worker_fails_alone(tmp_path):
    """Only the job that dies when it runs alone is charged: the jobs the broken pool took with
    it finish (review finding: they used to be failed with it)."""
    import offshift.sweep as sw

    jobs, _ = plan(load_spec(write_spec(tmp_path / "s.toml", seeds=(0, 1, 2, 3))), tmp_path / "res")
    (tmp_path / "res").mkdir()
    out = sw.run_local(jobs, str(tmp_path / "res"), workers=2, runner=_always_die)
    done = sorted(r["job"] for r in out if r["status"] == "completed")
    failed = [r for r in out if r["status"] == "failed"]
    assert done == ["1", "2", "3"] and [r["job"] for r in failed] == [jobs[0].key]
    assert f"died {sw.POOL_RESTARTS} times when it ran alone" in failed[0]["error"]


def test_a_lock_left_empty_by_a_dead_process_goes_stale_after_the_grace_period(tmp_path):
    from offshift.sweep import LOCK_WRITE_GRACE_S, _Lock

    path = tmp_path / "run" / ".lock"
    path.parent.mkdir()
    path.write_text("")  # created, then the process died before writing its pid
    assert not _Lock(path).acquire()  # young: perhaps being written right now
    old = time.time() - LOCK_WRITE_GRACE_S - 5
    os.utime(path, (old, old))
    lock = _Lock(path)
    assert lock.acquire() and json.loads(path.read_text())["pid"] == os.getpid()
    lock.release()
    assert not path.exists()
    path.write_text('{"pid": 1, "host": "elsewhere"}')  # another host's lock is never taken over
    os.utime(path, (old, old))
    assert not _Lock(path).acquire()


def test_a_stale_lock_taken_over_meanwhile_is_not_removed_again(tmp_path):
    """Sweep B judges a dead process's lock stale; sweep C takes it over first; B must then not
    remove C's fresh lock (both would run the job)."""
    import socket

    from offshift.sweep import _Lock

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    path = tmp_path / "run" / ".lock"
    path.parent.mkdir()
    path.write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "time": 0}))
    b, c = _Lock(path), _Lock(path)
    assert b._stale()  # B's judgement, before C acts
    assert c.acquire()  # C takes the stale lock over
    assert not b._take_over() and json.loads(path.read_text())["pid"] == os.getpid()
    assert not b.acquire()  # and B finds the job busy
    c.release()


def test_a_single_mode_job_under_way_from_an_older_sweep_resumes_as_it_was(tmp_path):
    """Older sweeps ran one job per terminal mode; a mode whose job folder holds checkpoints keeps
    that job (and its folder) instead of starting over inside the merged one (review finding)."""
    spec_path = write_spec(tmp_path / "s.toml", seeds=(0, 1))
    (old_plain, _), _ = plan(load_spec(spec_path), tmp_path / "res")  # terminal_modes = ["plain"]
    ckpt = tmp_path / "res" / "runs" / old_plain.key / "checkpoints" / "step_000000010.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    spec_path.write_text(spec_path.read_text().replace('terminal_modes = ["plain"]',
                                                       'terminal_modes = ["plain", "absorbing"]'))
    jobs, _ = plan(load_spec(spec_path), tmp_path / "res")
    assert [(j.params["trainer"]["seed"], j.params["terminal_mode"]) for j in jobs] == [
        (0, "plain"), (0, "absorbing"), (1, ["plain"] * 2 + ["absorbing"] * 2)]
    assert jobs[0].key == old_plain.key and set(jobs[0].run_keys) == set(old_plain.run_keys)
    assert len(jobs[0].run_keys) == len(jobs[1].run_keys) == 2 and len(jobs[2].run_keys) == 4
