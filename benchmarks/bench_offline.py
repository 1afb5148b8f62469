"""Throughput of the offline algorithms: updates/s, the batched-sweep ratio, % of matmul peak, d3rlpy.

    python benchmarks/bench_offline.py                    # 1 thread, ~2 s per measurement
    python benchmarks/bench_offline.py --threads 2 --seconds 10
    python benchmarks/bench_offline.py --d3rlpy-python /path/to/venv/bin/python

Prints, on Hopper-sized synthetic data (obs 11, action 3; every update gets a pre-sampled
minibatch so that only the update is timed, for offshift and d3rlpy alike):

1. the fp32 matmul peak of this machine (best of a few 2048^3 products) at --threads;
2. updates/s of BCQ and CQL at the ``paper`` and ``small`` presets (one agent, M=1);
3. the M=6 batched sweep against six single runs: seconds per 1000 updates of each and
   ``t(M=6) / t(M=1)`` (six shifts cost this many single runs' time; the goal at ``small``
   is <= 2);
4. the analytic matmul FLOPs of one CQL update and the fraction of the peak it reaches;
5. d3rlpy's updates/s at identical hyper-parameters and the speed-up, when d3rlpy can be
   imported here or by ``--d3rlpy-python`` (or $D3RLPY_PYTHON): d3rlpy is never a dependency
   of offshift; install it in a separate venv, e.g.
   ``python3 -m venv /work/bench-venv && /work/bench-venv/bin/pip install torch==2.13.0 d3rlpy``.
   Otherwise that part is skipped with a message.

CQL is timed after its behaviour-cloning warm-up (``policy_eval_start=0``), the phase that
costs the most and the one d3rlpy implements. Timings on a shared machine are noisy: re-run
on a quiet one for figures to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any, Callable

OBS_DIM, ACT_DIM = 11, 3  # Hopper


# -- timing -------------------------------------------------------------------------------
def rate(step: Callable[[int], Any], seconds: float, warmup: int = 3) -> float:
    """Calls per second of ``step(i)`` over at least ``seconds`` (after ``warmup`` calls)."""
    for i in range(warmup):
        step(i)
    n, start = 0, time.perf_counter()
    while True:
        step(warmup + n)
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds and n >= 3:
            return n / elapsed


def matmul_peak(n: int = 2048, repeats: int = 5) -> float:
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best


# -- offshift -----------------------------------------------------------------------------
HIDDEN = {  # what each preset means, for the d3rlpy configs and the FLOP count
    ("bcq", "paper"): dict(actor=[400, 300], critic=[400, 300], vae=[750, 750]),
    ("bcq", "small"): dict(actor=[64, 64], critic=[64, 64], vae=[128, 128]),
    ("cql", "paper"): dict(actor=[256, 256, 256], critic=[256, 256, 256]),
    ("cql", "small"): dict(actor=[64, 64, 64], critic=[64, 64, 64]),
}


def offshift_config(algo: str, preset: str, compile: bool):
    from offshift.algos import bcq, cql

    mod = {"bcq": bcq, "cql": cql}[algo]
    extra: dict[str, Any] = {"compile": compile}
    if algo == "cql":
        extra.update(policy_eval_start=0, policy_eval_fraction=None)  # time the full update, not the BC warm-up
    cfg = mod.Config(**{**mod.PRESETS[preset], **extra})
    h = HIDDEN[(algo, preset)]
    assert list(cfg.actor_hidden) == h["actor"] and list(cfg.critic_hidden) == h["critic"], (cfg, h)
    return mod, cfg


def batches(batch_size: int, members: int, n: int = 8):
    import torch

    from offshift.buffer import Batch

    g = torch.Generator().manual_seed(0)
    return [
        Batch(
            observations=torch.randn(batch_size, OBS_DIM, generator=g),
            actions=torch.rand(batch_size, ACT_DIM, generator=g) * 2 - 1,
            rewards=torch.randn(batch_size, members, generator=g),
            next_observations=torch.randn(batch_size, OBS_DIM, generator=g),
            terminations=(torch.rand(batch_size, generator=g) < 0.01).float(),
        )
        for _ in range(n)
    ]


def offshift_rate(algo: str, preset: str, members: int, seconds: float, compile: bool = False) -> float:
    from offshift.algos.registry import Spaces

    mod, cfg = offshift_config(algo, preset, compile)
    spaces = Spaces(obs_shape=(OBS_DIM,), discrete=False, action_dim=ACT_DIM, action_low=(-1.0,) * ACT_DIM,
                    action_high=(1.0,) * ACT_DIM)
    agent = mod.make(cfg, spaces, members=members, seed=0)
    data = batches(cfg.batch_size, members)
    return rate(lambda i: agent.update(data[i % len(data)]), seconds)


def mlp_macs(sizes: list[int]) -> int:
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def cql_update_flops(preset: str, members: int = 1) -> float:
    """Matmul FLOPs of one CQL update (2 per multiply-add; elementwise work not counted).

    forward: 2*rows*MACs; weight gradients: as much again; input gradients: as much again
    except for a first layer whose input needs none.
    """
    from offshift.algos import cql

    cfg = cql.Config(**cql.PRESETS[preset])
    b, k = cfg.batch_size, cfg.num_random
    actor = [OBS_DIM, *cfg.actor_hidden, 2 * ACT_DIM]
    critic = [OBS_DIM + ACT_DIM, *cfg.critic_hidden, 1]
    first = lambda s: s[0] * s[1]  # noqa: E731
    f = 0.0
    f += 2 * b * (3 * mlp_macs(actor) - first(actor))  # policy at s: forward + backward (no input grad)
    f += 2 * b * mlp_macs(actor)  # policy at s': forward only
    f += 2 * 2 * b * (2 * mlp_macs(critic))  # min(Q1,Q2)(s, a~): forward + input grads (detached weights)
    f += 2 * 2 * b * mlp_macs(critic)  # target critics at (s', a')
    rows = 2 * b * (1 + 3 * k)  # both critics at data + 3K sampled actions per state
    f += 2 * rows * (3 * mlp_macs(critic) - first(critic))  # forward + weight grads + input grads
    return f * members


# -- d3rlpy (runs wherever d3rlpy is importable; imports nothing from offshift) ----------------
def d3rlpy_rate(algo: str, preset: str, seconds: float) -> float:
    import d3rlpy
    import torch
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.torch_utility import TorchMiniBatch

    h = HIDDEN[(algo, preset)]
    if algo == "cql":
        b = 256
        config = d3rlpy.algos.CQLConfig(
            actor_encoder_factory=VectorEncoderFactory(hidden_units=h["actor"]),
            critic_encoder_factory=VectorEncoderFactory(hidden_units=h["critic"]),
            actor_learning_rate=1e-4, critic_learning_rate=3e-4, temp_learning_rate=1e-4,
            alpha_learning_rate=0.0,  # fixed conservative weight (no Lagrange), as offshift's default
            conservative_weight=5.0, n_action_samples=10, batch_size=b, gamma=0.99, tau=5e-3,
        )
    else:
        b = 100
        config = d3rlpy.algos.BCQConfig(
            actor_encoder_factory=VectorEncoderFactory(hidden_units=h["actor"]),
            critic_encoder_factory=VectorEncoderFactory(hidden_units=h["critic"]),
            imitator_encoder_factory=VectorEncoderFactory(hidden_units=h["vae"]),
            actor_learning_rate=1e-3, critic_learning_rate=1e-3, imitator_learning_rate=1e-3,
            batch_size=b, gamma=0.99, tau=0.005, lam=0.75, action_flexibility=0.05, n_action_samples=10, beta=0.5,
        )
    algo_obj = config.create(device="cpu:0")
    algo_obj.create_impl((OBS_DIM,), ACT_DIM)
    g = torch.Generator().manual_seed(0)
    data = [
        TorchMiniBatch(
            observations=torch.randn(b, OBS_DIM, generator=g),
            actions=torch.rand(b, ACT_DIM, generator=g) * 2 - 1,
            rewards=torch.randn(b, 1, generator=g),
            next_observations=torch.randn(b, OBS_DIM, generator=g),
            next_actions=torch.zeros(b, ACT_DIM),
            returns_to_go=torch.zeros(b, 1),
            terminals=(torch.rand(b, 1, generator=g) < 0.01).float(),
            intervals=torch.ones(b, 1),
            device="cpu:0",
        )
        for _ in range(8)
    ]
    return rate(lambda i: algo_obj.impl.update(data[i % len(data)], i), seconds)


def d3rlpy_rates(args: argparse.Namespace) -> dict[str, float] | str:
    """``{"bcq/paper": ups, ...}`` or the reason there are none."""
    keys = [f"{a}/{p}" for a in ("bcq", "cql") for p in ("paper", "small")]
    try:
        import d3rlpy  # noqa: F401

        return {k: d3rlpy_rate(*k.split("/"), args.seconds) for k in keys}
    except ImportError:
        pass
    python = args.d3rlpy_python or os.environ.get("D3RLPY_PYTHON")
    if not python:
        return ("d3rlpy is not importable here; pass --d3rlpy-python PATH (a venv with torch and d3rlpy, "
                "e.g. python3 -m venv /work/bench-venv && /work/bench-venv/bin/pip install torch==2.13.0 d3rlpy)")
    cmd = [python, os.path.abspath(__file__), "--d3rlpy-worker", "--threads", str(args.threads),
           "--seconds", str(args.seconds)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=1800)
    except (OSError, subprocess.SubprocessError) as e:
        err = getattr(e, "stderr", "") or ""
        return f"d3rlpy run with {python} failed: {e} {err.strip().splitlines()[-1:] if err else ''}"
    return json.loads(out.stdout.strip().splitlines()[-1])


# -- main -----------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads (the issue's reference figures: 2)")
    p.add_argument("--seconds", type=float, default=2.0, help="minimum time per measurement")
    p.add_argument("--members", type=int, default=6, help="sweep size for the batched-vs-single comparison")
    p.add_argument("--compile", action="store_true", help="also time offshift with compile=True")
    p.add_argument("--skip-d3rlpy", action="store_true")
    p.add_argument("--d3rlpy-python", default=None, help="python of a venv with d3rlpy (else $D3RLPY_PYTHON)")
    p.add_argument("--d3rlpy-worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    if args.d3rlpy_worker:
        keys = [f"{a}/{p_}" for a in ("bcq", "cql") for p_ in ("paper", "small")]
        print(json.dumps({k: d3rlpy_rate(*k.split("/"), args.seconds) for k in keys}))
        return

    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.seconds:g} s per measurement, "
          f"Hopper-sized data (obs {OBS_DIM}, action {ACT_DIM})")
    peak = matmul_peak()
    print(f"fp32 matmul peak (2048^3): {peak / 1e9:.1f} GFLOP/s\n")

    ours: dict[str, float] = {}
    print(f"{'algo/preset':<12} {'upd/s M=1':>10} {f'upd/s M={args.members}':>11} "
          f"{'s/1k upd M=1':>13} {f's/1k M={args.members}':>10} {f'{args.members} singles':>10} "
          f"{'t(M)/t(1)':>10} {f't(M)/{args.members}t(1)':>11}")
    for algo in ("bcq", "cql"):
        for preset in ("paper", "small"):
            key = f"{algo}/{preset}"
            r1 = ours[key] = offshift_rate(algo, preset, 1, args.seconds)
            rm = offshift_rate(algo, preset, args.members, args.seconds)
            t1, tm = 1000 / r1, 1000 / rm
            print(f"{key:<12} {r1:>10.1f} {rm:>11.1f} {t1:>13.2f} {tm:>10.2f} {args.members * t1:>10.2f} "
                  f"{tm / t1:>10.2f} {tm / (args.members * t1):>11.2f}")
            if args.compile:
                rc = offshift_rate(algo, preset, 1, args.seconds, compile=True)
                print(f"{'':<12} compile=True: {rc:.1f} upd/s (M=1), x{rc / r1:.2f} vs eager")

    print()
    for preset in ("paper", "small"):
        f = cql_update_flops(preset)
        achieved = f * ours[f"cql/{preset}"]
        print(f"CQL {preset}: {f / 1e9:.2f} GFLOP (matmul) per update -> {achieved / 1e9:.1f} GFLOP/s = "
              f"{100 * achieved / peak:.0f}% of the measured peak")

    print()
    if args.skip_d3rlpy:
        print("d3rlpy comparison skipped (--skip-d3rlpy)")
        return
    theirs = d3rlpy_rates(args)
    if isinstance(theirs, str):
        print(f"d3rlpy comparison skipped: {theirs}")
        return
    print("d3rlpy 2.x at identical hyper-parameters (same nets, batch, 10 sampled actions, no Lagrange):")
    for key, r in theirs.items():
        print(f"  {key:<12} d3rlpy {r:7.1f} upd/s   offshift {ours[key]:7.1f} upd/s   speed-up x{ours[key] / r:.2f}")


if __name__ == "__main__":
    sys.exit(main())
