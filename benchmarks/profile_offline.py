"""Where offshift's offline update spends its time: torch.profiler tables, allocations, page faults.

    python benchmarks/profile_offline.py                       # CQL small, M=1 and M=6
    python benchmarks/profile_offline.py --algo bcq --members 1,6 --updates 50
    python benchmarks/profile_offline.py --trace /tmp/cql.json # also a chrome trace

One thread, Hopper-sized synthetic data as in ``bench_offline.py``, the post-warm-up update
(CQL ``policy_eval_start=0``). Prints for each member count:

* the top ops by self CPU time (ms per update), and the same grouped by input shapes;
* allocations per update (count and bytes, from ``profile_memory``), the copies
  (``aten::cat``, ``aten::copy_``, ``aten::clone``, ``aten::contiguous``) with their shapes;
* host syncs (``aten::item`` / ``aten::_local_scalar_dense``) per update;
* minor page faults per update (``getrusage``), without the profiler attached;
* the Python/dispatch share: wall time per update minus the summed self time of all ops.

Profiler figures taken on a busy machine inflate every op alike; the shares are what matter.

Page faults: a bare process that builds its agent on synthetic data and frees no large buffer
first keeps glibc's dynamic mmap/trim thresholds low, so the update's buffers are handed back to the
kernel and faulted in again every update (BCQ small M = 6: ~1,600 faults per update, ~30 % of
its time, 2026-12-21). A real run does not see this: loading the dataset frees a large buffer,
which raises the thresholds, and ``offshift train`` (BCQ small, six shifts) or ``offshift
online`` (RRS) fault and run alike with and without fixed thresholds (``mallopt``). So
:func:`make` frees one 24 MiB buffer first, as a run's data loading does (BCQ small M = 6 then
has 0.7 faults per update); bench_offline.py measures after its 2048^3 matmul peak, which does
the same.
"""

from __future__ import annotations

import argparse
import collections
import os
import resource
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_offline as BO  # noqa: E402


def load() -> str:
    l1, l5, l15 = os.getloadavg()
    return f"load {l1:.2f}/{l5:.2f}/{l15:.2f}"


def make(algo: str, members: int):
    import torch

    from offshift.algos.registry import Spaces

    torch.ones(24 << 18)  # a freed 24 MiB buffer raises glibc's thresholds, as loading a dataset does

    mod, cfg = BO.offshift_config(algo, "small", False)
    spaces = Spaces(obs_shape=(BO.OBS_DIM,), discrete=False, action_dim=BO.ACT_DIM,
                    action_low=(-1.0,) * BO.ACT_DIM, action_high=(1.0,) * BO.ACT_DIM)
    agent = mod.make(cfg, spaces, members=members, seed=0)
    return agent, BO.batches(cfg.batch_size, members)


def profile(algo: str, members: int, updates: int, top: int, trace: str | None, do_profile: bool = True) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as tprofile

    agent, data = make(algo, members)
    for i in range(10):
        agent.update(data[i % len(data)])

    # page faults and wall time without the profiler
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(updates):
        agent.update(data[i % len(data)])
    wall = (time.perf_counter() - t0) / updates
    cpu = (time.process_time() - c0) / updates
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / updates

    print(f"\n=== {algo.upper()} small M={members}: {1e3 * wall:.2f} ms/update wall, {1e3 * cpu:.2f} ms CPU "
          f"({1 / cpu:.1f} upd/cpu-s, {1 / wall:.1f} upd/s), {faults:.1f} minor page faults/update   [{load()}]")
    if not do_profile:
        return
    with tprofile(activities=[ProfilerActivity.CPU], record_shapes=True, profile_memory=True) as prof:
        for i in range(updates):
            agent.update(data[i % len(data)])
    if trace:
        prof.export_chrome_trace(trace.replace(".json", f"-{algo}-M{members}.json"))

    ka = prof.key_averages()
    total_self = sum(e.self_cpu_time_total for e in ka) / updates / 1e3  # ms (profiler clock: wall)
    calls = sum(e.count for e in ka if not e.key.startswith(("autograd::", "Optimizer."))) / updates
    print(f"    profiled: ops' summed self time {total_self:.2f} ms/update (wall clock, profiler attached); "
          f"{calls:.0f} op calls/update (each costs ~2-10 us of dispatch on top of its kernel)")

    rows = sorted(ka, key=lambda e: -e.self_cpu_time_total)[:top]
    print(f"    {'op':<38} {'ms/upd':>7} {'share':>6} {'calls/upd':>9} {'alloc MB/upd':>12}")
    for e in rows:
        print(f"    {e.key[:38]:<38} {e.self_cpu_time_total / updates / 1e3:7.3f} "
              f"{100 * e.self_cpu_time_total / updates / 1e3 / total_self:5.1f}% {e.count / updates:9.1f} "
              f"{max(0, e.self_cpu_memory_usage) / updates / 2**20:12.2f}")

    print("    by input shape (top):")
    by_shape = sorted(prof.key_averages(group_by_input_shape=True), key=lambda e: -e.self_cpu_time_total)[:top]
    for e in by_shape:
        shapes = str(e.input_shapes)[:90]
        ms = e.self_cpu_time_total / updates / 1e3
        print(f"    {e.key[:24]:<24} {ms:7.3f} ms {e.count / updates:5.1f}x {shapes}")

    copies = [e for e in prof.key_averages(group_by_input_shape=True)
              if e.key in ("aten::cat", "aten::copy_", "aten::clone", "aten::contiguous", "aten::expand",
                           "aten::repeat", "aten::stack", "aten::index", "aten::full", "aten::fill_", "aten::zero_")]
    copies.sort(key=lambda e: -e.self_cpu_time_total)
    tot_copy = sum(e.self_cpu_time_total for e in copies) / updates / 1e3
    print(f"    copies/fills: {tot_copy:.3f} ms/update ({100 * tot_copy / total_self:.1f}% of op time); largest:")
    for e in copies[:8]:
        print(f"      {e.key:<16} {e.self_cpu_time_total / updates / 1e3:7.3f} ms {e.count / updates:5.1f}x "
              f"{str(e.input_shapes)[:100]}")

    syncs = sum(e.count for e in ka if e.key in ("aten::item", "aten::_local_scalar_dense")) / updates
    print(f"    host syncs (aten::item/_local_scalar_dense): {syncs:.1f} per update")

    # allocations: count the memory events of the raw profile
    n_alloc, bytes_alloc, big = 0, 0, collections.Counter()
    for ev in prof.events():
        if ev.cpu_memory_usage > 0:
            n_alloc += 1
            bytes_alloc += ev.cpu_memory_usage
            if ev.cpu_memory_usage >= 1 << 20:
                big[ev.key] += ev.cpu_memory_usage
    print(f"    allocations: {n_alloc / updates:.0f} per update, {bytes_alloc / updates / 2**20:.1f} MB/update; "
          "ops allocating >= 1 MB at a time: "
          + ", ".join(f"{k} {v / updates / 2**20:.1f} MB" for k, v in big.most_common(6)))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algo", default="cql", choices=("cql", "bcq"))
    p.add_argument("--members", default="1,6")
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--trace", default=None, help="chrome trace path prefix (...json)")
    p.add_argument("--no-profile", action="store_true", help="only the timing and page-fault line")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread, LD_PRELOAD={os.environ.get('LD_PRELOAD', '')!r}, "
          f"GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}, {load()}")
    for m in (int(x) for x in args.members.split(",")):
        profile(args.algo, m, args.updates, args.top, args.trace, not args.no_profile)


if __name__ == "__main__":
    sys.exit(main())
