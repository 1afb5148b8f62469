"""Data-layer throughput: load and relabel-and-write, against a raw h5py read+write of the same arrays.

Builds a Hopper-shaped dataset (obs 11, act 3, float32; 1000-step episodes, some ending early
with a termination) of ``--transitions`` rows, once as a D4RL file and once as Minari datasets
(HDF5 and Arrow backends) in a temporary folder, and prints:

* load time of each format through offshift; for datasets offshift did not write (the one
  Minari's ``create_dataset_from_buffers`` wrote, and Arrow) both the first load (one read
  per episode, then the user-level read cache is written) and a later load (cache hit);
* relabel-and-write time (load -> relabel -> save, as ``offshift relabel`` does);
* each divided by the physical limit: reading (or reading and writing) the same flat arrays
  with plain h5py;
* Minari's own per-episode API flattening a Minari dataset of ``--minari-api-transitions``
  rows (it is slow, so it runs on a smaller copy by default), next to offshift on the same.

Run: ``python benchmarks/bench_data.py [--transitions 1000000] [--repeat 3]``. Timings are
wall-clock, best of ``--repeat``; the page cache is warm (every file was just written). The
read cache goes to a folder inside the work folder (``OFFSHIFT_CACHE_DIR``), not ~/.cache.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")


def synthetic(n: int, episode_len: int, seed: int) -> dict[str, np.ndarray]:
    """Hopper-shaped flat arrays with 1000-step episodes, ~30% ending early in a termination."""
    rng = np.random.default_rng(seed)
    lengths = []
    while sum(lengths) < n:
        lengths.append(int(rng.integers(50, episode_len)) if rng.random() < 0.3 else episode_len)
    lengths[-1] -= sum(lengths) - n
    if lengths[-1] <= 0:
        lengths.pop()
        lengths[-1] += n - sum(lengths)
    obs_rows = rng.standard_normal((n + len(lengths), 11)).astype(np.float32)  # T+1 rows per episode
    ep_of = np.repeat(np.arange(len(lengths)), lengths)
    rows = np.arange(n) + ep_of
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    ends = np.cumsum(lengths) - 1
    for e, end in enumerate(ends):
        (timeouts if lengths[e] == episode_len or e == len(lengths) - 1 else terminals)[end] = True
    return {
        "observations": obs_rows[rows],
        "next_observations": obs_rows[rows + 1],
        "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }


def write_with_minari(data, dataset_id: str) -> None:
    """The same episodes through Minari's own writer (chunked datasets, no offshift index)."""
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    from offshift.data.minari_io import episode_observations

    rows = episode_observations(data)
    bufs = []
    for e, (s, t) in enumerate(zip(data.episode_starts, data.episode_ends)):
        bufs.append(EpisodeBuffer(
            id=e, seed=e, observations=rows[s + e : t + e + 1], actions=data.actions[s:t], rewards=data.rewards[s:t],
            terminations=data.terminations[s:t], truncations=data.truncations[s:t]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            dataset_id, bufs, observation_space=gym.spaces.Box(-np.inf, np.inf, (11,), np.float32),
            action_space=gym.spaces.Box(-1, 1, (3,), np.float32), data_format="hdf5")


def best(fn, repeat: int, setup=None) -> float:
    times = []
    for _ in range(repeat):
        if setup is not None:
            setup()
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def settle(folder: Path) -> None:
    """Backdate a just-written dataset's files, as if written a while ago: offshift does not cache
    a source whose files changed in the last two seconds (their mtimes may not show a change yet)."""
    t = time.time_ns() - 60 * 10**9
    for p in folder.rglob("*"):
        if p.is_file():
            os.utime(p, ns=(t, t))


def uncache(folder: Path):
    """A setup that removes the dataset's user-level cache file, so the next load is a first load."""
    from offshift.data.minari_io import cache_file

    def go() -> None:
        dest = cache_file(folder)
        if dest is not None and dest.exists():
            dest.unlink()
    return go


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--minari-api-transitions", type=int, default=200_000,
                   help="size of the copy that Minari's per-episode API flattens (0: skip)")
    p.add_argument("--episode-len", type=int, default=1000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tmp", default=None, help="work folder (default: a fresh temporary folder, removed after)")
    args = p.parse_args()

    tmp = Path(args.tmp or tempfile.mkdtemp(prefix="offshift-bench-"))
    tmp.mkdir(parents=True, exist_ok=True)
    os.environ["MINARI_DATASETS_PATH"] = str(tmp / "minari")
    os.environ["OFFSHIFT_CACHE_DIR"] = str(tmp / "cache")
    try:
        run(args, tmp)
    finally:
        if args.tmp is None:
            shutil.rmtree(tmp, ignore_errors=True)


def run(args: argparse.Namespace, tmp: Path) -> None:
    import h5py

    from offshift.data.d4rl_io import load_d4rl, save_d4rl
    from offshift.data.minari_io import load_minari, save_minari
    from offshift.relabel import relabel

    n, rep = args.transitions, args.repeat
    arrays = synthetic(n, args.episode_len, args.seed)
    d4rl = tmp / "hopper-like.hdf5"
    with h5py.File(d4rl, "w") as f:
        for k in KEYS:
            f.create_dataset(k, data=arrays[k])
    mb = sum(a.nbytes for a in arrays.values()) / 1e6

    def raw_read() -> dict[str, np.ndarray]:
        with h5py.File(d4rl, "r") as f:
            return {k: f[k][()] for k in KEYS}

    def raw_read_write() -> None:
        got = raw_read()
        got["rewards"] = got["rewards"] + np.float32(1.0)
        out = tmp / "raw-out.hdf5"
        with h5py.File(out, "w") as f:
            for k in KEYS:
                f.create_dataset(k, data=got[k])
        out.unlink()

    t_raw_r = best(raw_read, rep)
    t_raw_rw = best(raw_read_write, rep)

    data = load_d4rl(d4rl)
    save_minari(data.replace(meta=data.meta.replace(dataset_id="bench/hopper-like-v0")), "bench/hopper-like-v0")
    write_with_minari(data, "bench/hopper-like-by-minari-v0")
    save_minari(data.replace(meta=data.meta.replace(dataset_id="bench/hopper-like-arrow-v0")),
                "bench/hopper-like-arrow-v0", data_format="arrow")

    def relabel_write(load, save, dest):
        def go():
            d = relabel(load(), shift=1.0)
            save(d, dest)
            shutil.rmtree(dest) if Path(dest).is_dir() else Path(dest).unlink()
        return go

    rows = []
    t = best(lambda: load_d4rl(d4rl), rep)
    t_rw = best(relabel_write(lambda: load_d4rl(d4rl), lambda d, p: save_d4rl(d, p), tmp / "relabeled.hdf5"), rep)
    rows.append(("D4RL .hdf5", t, t_rw))
    root = Path(os.environ["MINARI_DATASETS_PATH"])
    for did in ("bench/hopper-like-by-minari-v0", "bench/hopper-like-arrow-v0"):
        settle(root / did)
    for name, fmt, did, first in (
        ("Minari hdf5 *", "hdf5", "bench/hopper-like-v0", False),
        ("Minari hdf5 1st", "hdf5", "bench/hopper-like-by-minari-v0", True),
        ("Minari hdf5 2nd", "hdf5", "bench/hopper-like-by-minari-v0", False),
        ("Minari arrow 1st", "arrow", "bench/hopper-like-arrow-v0", True),
        ("Minari arrow 2nd", "arrow", "bench/hopper-like-arrow-v0", False),
    ):
        setup = uncache(root / did) if first else None
        if not first:
            load_minari(did)  # make sure the cache exists
        t = best(lambda did=did: load_minari(did), rep, setup)
        t_rw = best(relabel_write(lambda did=did: load_minari(did),
                                  lambda d, p, fmt=fmt: save_minari(d, "bench/out-v0", data_format=fmt),
                                  root / "bench/out-v0"), rep, setup)
        rows.append((name, t, t_rw))

    episodes = data.num_episodes
    print(f"{n} transitions, {episodes} episodes, {mb:.0f} MB of arrays (obs 11, act 3, float32)")
    print(f"physical limit (raw h5py, flat arrays): read {t_raw_r:.3f} s, read+write {t_raw_rw:.3f} s")
    print(f"{'format':<18}{'load s':>9}{'x raw read':>12}{'relabel+write s':>17}{'x raw r+w':>11}")
    for name, tl, trw in rows:
        print(f"{name:<18}{tl:>9.3f}{tl / t_raw_r:>12.1f}{trw:>17.3f}{trw / t_raw_rw:>11.1f}")
    print("* written by offshift: loads through its in-folder flat index (offshift_flat.hdf5). The other\n"
          "  'Minari hdf5' rows were written by Minari's create_dataset_from_buffers: '1st' reads it episode\n"
          "  by episode and writes offshift's user-level read cache ($OFFSHIFT_CACHE_DIR/minari), '2nd' loads\n"
          "  through that cache (so do the Arrow rows); every relabel+write writes Minari's layout (plus the\n"
          "  in-folder index for hdf5).")

    m = min(args.minari_api_transitions, n)
    if m > 0:
        import minari

        small = data.replace(
            **{k: getattr(data, k)[:m] for k in ("observations", "actions", "rewards", "next_observations",
                                                  "terminations", "truncations")},
            episode_starts=data.episode_starts[data.episode_starts < m],
        )
        small = small.replace(truncations=small.truncations.copy())
        small.truncations[-1] = not small.terminations[-1]
        for fmt in ("hdf5", "arrow"):
            did = f"bench/api-{fmt}-v0"
            if fmt == "hdf5":
                write_with_minari(small, did)  # no offshift index: the episode-by-episode path
            else:
                save_minari(small.replace(meta=small.meta.replace(dataset_id=did)), did, data_format=fmt)
            settle(root / did)

            def api(did=did):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ds = minari.load_dataset(did)
                    eps = list(ds.iterate_episodes())
                obs = np.concatenate([e.observations[:-1] for e in eps])
                nxt = np.concatenate([e.observations[1:] for e in eps])
                return obs, nxt, np.concatenate([e.actions for e in eps]), np.concatenate([e.rewards for e in eps])

            t_api = best(api, 1)
            t_first = best(lambda did=did: load_minari(did), rep, uncache(root / did))
            t_off = best(lambda did=did: load_minari(did), rep)
            print(f"Minari {fmt} per-episode API on {m} transitions ({small.num_episodes} episodes): {t_api:.3f} s; "
                  f"offshift first load: {t_first:.3f} s ({t_api / t_first:.1f}x faster), "
                  f"cached: {t_off:.3f} s ({t_api / t_off:.1f}x faster)")


if __name__ == "__main__":
    main()
