"""Throughput of the offline algorithms: updates/s, the batched-sweep ratio, % of matmul peak, d3rlpy.

    python benchmarks/bench_offline.py                    # 1 thread, ~2 s per measurement
    python benchmarks/bench_offline.py --threads 2 --seconds 10
    python benchmarks/bench_offline.py --d3rlpy-python /path/to/venv/bin/python
    python benchmarks/bench_offline.py --tcmalloc         # re-exec under LD_PRELOAD=libtcmalloc_minimal

Prints, on Hopper-sized synthetic data (obs 11, action 3; every update gets a pre-sampled
minibatch so that only the update is timed, for offshift and d3rlpy alike):

1. the fp32 matmul peak of this machine (best of a few 2048^3 products) at --threads;
2. updates/s of BCQ and CQL at the ``paper`` and ``small`` presets (one agent, M=1);
3. the M=6 batched sweep against six single runs: seconds per 1000 updates of each and
   ``t(M=6) / t(M=1)`` (six shifts cost this many single runs' time; the goal at ``small``
   is <= 2);
4. the analytic matmul FLOPs of one BCQ and one CQL update (forward 2*m*n*k per product,
   backward twice that: weight and input gradients, no input gradient where an input needs
   none), at M=1 and M=--members, and the fraction of the peak offshift reaches; also the rate
   of single-thread matmuls of the update's own shapes (``--shapes``);
5. the JAX reference of ``bench_jax.py`` (when jax is importable: a benchmark-only extra,
   ``pip install jax jaxlib``) at the small preset, side by side, and offshift's ratio to it;
6. d3rlpy's updates/s at identical hyper-parameters and the speed-up, when d3rlpy can be
   imported here (then timed in ``--d3rlpy-rounds`` rounds alternating with offshift, M = 1,
   medians) or by ``--d3rlpy-python`` (or $D3RLPY_PYTHON; then after offshift, in another
   process, so not paired): d3rlpy is never a dependency
   of offshift; install it in a separate venv, e.g.
   ``python3 -m venv /work/bench-venv && /work/bench-venv/bin/pip install torch==2.13.0 d3rlpy``,
   or into this venv without touching its torch: ``pip install --no-deps d3rlpy==2.8.1 &&
   pip install tqdm h5py gym click structlog colorama dataclasses-json scikit-learn``
   (d3rlpy 2.8.1 pins gymnasium==1.0.0, which --no-deps skips; its update path does not need it).
   Otherwise that part is skipped with a message.
7. with ``--compile``, offshift at ``compile=True`` beside each eager row, at M=1 and M=--members,
   and in the JAX and d3rlpy comparisons: the whole update (losses, gradients by ``torch.func``
   or written out, Adam steps, targets) as one inductor graph, for BCQ and CQL alike. The first
   update's time is printed too: it is the compile (shorter when inductor's on-disk cache is warm).

Every rate is printed with ``os.getloadavg()``: a figure taken at a load above ~1 on this
two-core machine is a busy-machine figure, not one to quote.

CQL is timed after its behaviour-cloning warm-up (``policy_eval_start=0``), the phase that
costs the most and the one d3rlpy implements. Timings on a shared machine are noisy: re-run
on a quiet one for figures to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

OBS_DIM, ACT_DIM = 11, 3  # Hopper


# -- timing -------------------------------------------------------------------------------
CPU_WALL: list[float] = [1.0]  # the last measurement's CPU time / wall time (1.0: the process had its core)
FIRST_CALL: list[float] = [0.0]  # the last measurement's first call, in seconds (with compile=True: the compile)


def rate(step: Callable[[int], Any], seconds: float, warmup: int = 3) -> float:
    """Calls per second of ``step(i)`` over at least ``seconds`` (after ``warmup`` calls).

    Also leaves the measurement's CPU/wall ratio in ``CPU_WALL[0]``: below ~0.95 the process
    was descheduled (a busy machine), and ``rate / CPU_WALL[0]`` is the rate per CPU-second.
    """
    t0 = time.perf_counter()
    step(0)
    FIRST_CALL[0] = time.perf_counter() - t0
    for i in range(1, warmup):
        step(i)
    n, start, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        step(warmup + n)
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds and n >= 3:
            CPU_WALL[0] = (time.process_time() - c0) / elapsed
            return n / elapsed


def matmul_peaks(n: int = 2048, repeats: int = 8) -> tuple[float, float]:
    """fp32 ``n^3`` matmul FLOP/s: (best by wall time, best by CPU time). One thread: on a busy
    machine the CPU-time figure is the core's rate while the process ran.

    Into a preallocated output: ``a @ b`` would allocate a fresh 16 MiB result per product,
    which glibc maps and the product then page-faults in (measured here: ~100 GFLOP/s instead
    of ~155, the allocator, not the core)."""
    import torch

    a, b, out = torch.randn(n, n), torch.randn(n, n), torch.empty(n, n)
    torch.mm(a, b, out=out)
    best_w = best_c = float("inf")
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        torch.mm(a, b, out=out)
        best_w = min(best_w, time.perf_counter() - t)
        best_c = min(best_c, time.process_time() - c)
    return 2 * n**3 / best_w, 2 * n**3 / max(best_c, 1e-9)


def matmul_peak(n: int = 2048, repeats: int = 8) -> float:
    return matmul_peaks(n, repeats)[0]


def pin_to_one_cpu(cpu: int | None = None) -> int:
    """Pin this process, every thread it has and every thread it will start, to one CPU.

    One thread means one core: jaxlib's CPU client runs the compiled update on worker threads
    of its own (measured here: 1.2-1.3 CPU-seconds per second without the pin), which the XLA
    flags do not stop. ``sched_setaffinity`` acts on one thread, so each thread is pinned.
    Returns the CPU."""
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[-1] if cpu is None else cpu
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except OSError:
            pass
    return cpu


def load() -> str:
    l1, l5, l15 = os.getloadavg()
    return f"load {l1:.2f}/{l5:.2f}/{l15:.2f}"


# gperftools' allocator (Debian/Ubuntu: libtcmalloc-minimal4). It changes no number, only how
# fast the many short-lived activation buffers of an update are had: CQL small here, quiet
# (load < 1, alternated twice in fresh processes): M=1 50.2/47.2 -> 53.6/54.9 upd/s,
# M=6 8.9/8.6 -> 9.4/9.5; BCQ small mixed (M=1 212/234 -> 251/268, M=6 115/115 -> 97/128).
TCMALLOC = "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4"


def reexec_with_tcmalloc(script: str, argv: list[str] | None) -> None:
    """Replace this process by ``script argv`` under ``LD_PRELOAD=TCMALLOC`` (once: a no-op
    when it is preloaded already). The allocator must be there before the first allocation."""
    if "tcmalloc" in os.environ.get("LD_PRELOAD", ""):
        return
    if not os.path.exists(TCMALLOC):
        sys.exit(f"--tcmalloc: {TCMALLOC} not found (apt install libtcmalloc-minimal4)")
    env = dict(os.environ, LD_PRELOAD=TCMALLOC)
    os.execve(sys.executable, [sys.executable, os.path.abspath(script), *(sys.argv[1:] if argv is None else argv)], env)


def shape_rates(repeats: int = 20) -> list[tuple[str, float]]:
    """GFLOP/s-worth rates (FLOP/s) of single-thread matmuls of the small presets' own shapes."""
    import torch

    g = torch.Generator().manual_seed(0)
    r = 256 * 31  # CQL small: 1 + 3K = 31 rows per state, B = 256
    cases = [
        ("CQL small critic rows fwd  bmm [2,7936,64]x[2,64,64]", (2, r, 64), (2, 64, 64)),
        ("CQL small critic rows dW   bmm [2,64,7936]x[2,7936,64]", (2, 64, r), (2, r, 64)),
        ("CQL small rows, 8 chunks   bmm [2,992,64]x[2,64,64]", (2, r // 8, 64), (2, 64, 64)),
        ("CQL small rows M=6         bmm [12,7936,64]x[12,64,64]", (12, r, 64), (12, 64, 64)),
        ("BCQ small target rows      bmm [2,1000,64]x[2,64,64]", (2, 1000, 64), (2, 64, 64)),
        ("BCQ small VAE              bmm [1,1000,128]x[1,128,128]", (1, 1000, 128), (1, 128, 128)),
        ("CQL paper critic rows fwd  bmm [2,7936,256]x[2,256,256]", (2, r, 256), (2, 256, 256)),
    ]
    out = []
    for name, sa, sb in cases:
        a, b = torch.randn(*sa, generator=g), torch.randn(*sb, generator=g)
        o = torch.empty(sa[0], sa[1], sb[2])
        torch.bmm(a, b, out=o)
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            torch.bmm(a, b, out=o)
            best = min(best, time.perf_counter() - t)
        out.append((name, 2 * sa[0] * sa[1] * sa[2] * sb[2] / best))
    return out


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


def offshift_agent(algo: str, preset: str, members: int, compile: bool = False,
                   device: str = "cpu") -> tuple[Any, list[Any]]:
    """An offshift agent on Hopper-sized spaces and its pre-sampled minibatches (:func:`batches`) on ``device``."""
    import dataclasses

    import torch

    from offshift.algos.registry import Spaces

    mod, cfg = offshift_config(algo, preset, compile)
    spaces = Spaces(obs_shape=(OBS_DIM,), discrete=False, action_dim=ACT_DIM, action_low=(-1.0,) * ACT_DIM,
                    action_high=(1.0,) * ACT_DIM)
    agent = mod.make(cfg, spaces, members=members, seed=0, device=device)
    data = [dataclasses.replace(b, **{f.name: getattr(b, f.name).to(device) for f in dataclasses.fields(b)
                                      if isinstance(getattr(b, f.name), torch.Tensor)})
            for b in batches(cfg.batch_size, members)]
    return agent, data


def offshift_step(agent: Any, data: list[Any]) -> Callable[[int], Any]:
    """The timed call: update ``i`` on pre-sampled minibatch ``i mod len(data)``."""
    return lambda i: agent.update(data[i % len(data)])


def offshift_rate(algo: str, preset: str, members: int, seconds: float, compile: bool = False,
                  device: str = "cpu") -> float:
    import torch

    agent, data = offshift_agent(algo, preset, members, compile, device)
    if device == "cpu":
        return rate(offshift_step(agent, data), seconds)

    def step(i: int) -> None:  # an accelerator runs asynchronously: every 20th update waits for it
        agent.update(data[i % len(data)])
        if i % 20 == 19:
            torch.cuda.synchronize()

    r = rate(step, seconds, warmup=20)
    torch.cuda.synchronize()
    return r


def mlp_macs(sizes: list[int]) -> int:
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def mlp_pass_flops(
    sizes: list[int], rows: int, *, weight_grads: bool, input_grads: bool, first_input_grad: bool
) -> int:
    """Matmul FLOPs of an MLP on ``rows`` rows: forward 2*rows*MACs; weight gradients as much
    again; input gradients as much again, less the first layer's unless its input needs one."""
    macs, first = mlp_macs(sizes), sizes[0] * sizes[1]
    f = macs
    if weight_grads:
        f += macs
    if input_grads:
        f += macs - (0 if first_input_grad else first)
    elif weight_grads:  # backprop through the hidden layers needs their input gradients
        f += macs - first
    return 2 * rows * f


def cql_update_terms(preset: str, members: int = 1) -> dict[str, float]:
    """Matmul FLOPs of one CQL update, term by term (2 per multiply-add; elementwise work not counted)."""
    from offshift.algos import cql

    cfg = cql.Config(**cql.PRESETS[preset])
    b, k, m = cfg.batch_size, cfg.num_random, members
    actor = [OBS_DIM, *cfg.actor_hidden, 2 * ACT_DIM]
    critic = [OBS_DIM + ACT_DIM, *cfg.critic_hidden, 1]
    fwd = dict(weight_grads=False, input_grads=False, first_input_grad=False)
    return {
        # policy at s: forward + weight grads (its input, the state, needs no gradient)
        "policy at s (fwd+bwd)": m * mlp_pass_flops(actor, b, weight_grads=True, input_grads=False,
                                                    first_input_grad=False),
        "policy at s' (fwd)": m * mlp_pass_flops(actor, b, **fwd),
        # min(Q1,Q2)(s, a~) through detached critic weights: forward + input gradients down to a~
        "twin Q(s, a~) (fwd + dQ/da)": 2 * m * mlp_pass_flops(critic, b, weight_grads=False, input_grads=True,
                                                      first_input_grad=True),
        "target twin Q(s', a') (fwd)": 2 * m * mlp_pass_flops(critic, b, **fwd),
        # both critics at the data action and 3K sampled actions per state: forward + weight grads
        f"critic rows 2x{b}x(1+3*{k}) (fwd+bwd)": 2 * m * mlp_pass_flops(critic, b * (1 + 3 * k), weight_grads=True,
                                                                  input_grads=False, first_input_grad=False),
    }


def cql_update_flops(preset: str, members: int = 1) -> float:
    """Matmul FLOPs of one CQL update with ``members`` members (see :func:`cql_update_terms`)."""
    return float(sum(cql_update_terms(preset, members).values()))


def bcq_update_terms(preset: str, members: int = 1) -> dict[str, float]:
    """Matmul FLOPs of one BCQ update, term by term; the VAE (and its decodes) are shared by the members."""
    from offshift.algos import bcq

    cfg = bcq.Config(**bcq.PRESETS[preset])
    b, n, m = cfg.batch_size, cfg.num_sampled_actions, members
    lat = cfg.latent_dim or 2 * ACT_DIM
    enc = [OBS_DIM + ACT_DIM, *cfg.vae_hidden, 2 * lat]
    dec = [OBS_DIM + lat, *cfg.vae_hidden, ACT_DIM]
    actor = [OBS_DIM + ACT_DIM, *cfg.actor_hidden, ACT_DIM]
    critic = [OBS_DIM + ACT_DIM, *cfg.critic_hidden, 1]
    fwd = dict(weight_grads=False, input_grads=False, first_input_grad=False)
    return {
        "VAE encoder (fwd+bwd)": mlp_pass_flops(enc, b, weight_grads=True, input_grads=False, first_input_grad=False),
        # the decoder's input z depends on the encoder: its first layer needs an input gradient too
        "VAE decoder (fwd+bwd)": mlp_pass_flops(dec, b, weight_grads=True, input_grads=True, first_input_grad=True),
        f"target decode {b}x{n} (fwd)": mlp_pass_flops(dec, b * n, **fwd),
        f"target actor' {b}x{n} (fwd)": m * mlp_pass_flops(actor, b * n, **fwd),
        f"target twin Q' {b}x{n} (fwd)": 2 * m * mlp_pass_flops(critic, b * n, **fwd),
        "critic twin Q (fwd+bwd)": 2 * m * mlp_pass_flops(critic, b, weight_grads=True, input_grads=False,
                                                   first_input_grad=False),
        "actor decode (fwd)": mlp_pass_flops(dec, b, **fwd),
        "actor (fwd+bwd)": m * mlp_pass_flops(actor, b, weight_grads=True, input_grads=False, first_input_grad=False),
        "Q1 at actor's action (fwd + dQ/da)": m * mlp_pass_flops(critic, b, weight_grads=False, input_grads=True,
                                                         first_input_grad=True),
    }


def update_flops(algo: str, preset: str, members: int = 1) -> float:
    terms = {"cql": cql_update_terms, "bcq": bcq_update_terms}[algo](preset, members)
    return float(sum(terms.values()))


def jax_rates(members: list[int], seconds: float, variant: str, rounds: int,
              compile: bool) -> dict[str, tuple[dict[str, float], dict[str, float]]] | str:
    """``{"bcq/small/M=1": (median upd/s, median upd/CPU-s), ...}``, each a dict over ``offshift``,
    ``offshift compiled`` (with ``compile``) and ``jax ...``: bench_jax's reference (one thread)
    timed in alternating rounds with offshift, or why there are none."""
    if "jax" in sys.modules:
        return "jax was imported before its XLA_FLAGS could be set"
    try:
        import bench_jax as BJ  # sets XLA_FLAGS (one thread) before it imports jax
    except ImportError:
        return "jax is not importable here (benchmark-only extra: pip install jax jaxlib)"

    out = {}
    for algo in ("bcq", "cql"):
        for m in members:
            out[f"{algo}/small/M={m}"] = BJ.side_by_side(algo, m, [variant], seconds, rounds, compile=compile)
    return out


# -- d3rlpy (runs wherever d3rlpy is importable; imports nothing from offshift) ----------------
def d3rlpy_rate(algo: str, preset: str, seconds: float) -> float:
    return rate(d3rlpy_step(algo, preset), seconds)


def d3rlpy_step(algo: str, preset: str) -> Callable[[int], Any]:
    """d3rlpy's update at offshift's hyper-parameters on pre-sampled minibatches, as a timed call."""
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
            # Lagrange on, as offshift's paper and small presets: d3rlpy's alpha' multiplies
            # w*(gap - threshold), offshift's (w*gap - 5): threshold 5/w is the same condition
            alpha_learning_rate=3e-4, initial_alpha=1.0, alpha_threshold=5.0 / 5.0,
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
    return lambda i: algo_obj.impl.update(data[i % len(data)], i)


def paired_d3rlpy(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """With d3rlpy importable here: ``{"bcq/paper": {"offshift": ups, "offshift compiled": ups,
    "d3rlpy": ups}, ...}``, medians of ``--d3rlpy-rounds`` rounds that alternate the three (M = 1),
    so that a drift of the host's speed falls on every side alike."""
    out = {}
    for key in (f"{a}/{p}" for a in ("bcq", "cql") for p in args.presets.split(",")):
        algo, preset = key.split("/")
        steps = {}
        for name, compile in (("offshift", False), ("offshift compiled", True))[: 1 + args.compile]:
            steps[name] = offshift_step(*offshift_agent(algo, preset, 1, compile))
        steps["d3rlpy"] = d3rlpy_step(algo, preset)
        rounds: dict[str, list[float]] = {k: [] for k in steps}
        for _ in range(args.d3rlpy_rounds):
            for k, step in steps.items():
                rounds[k].append(rate(step, args.seconds))
        out[key] = {k: statistics.median(v) for k, v in rounds.items()}
        print(f"  {key:<12} " + "   ".join(f"{k} {min(v):.1f}-{max(v):.1f}" for k, v in rounds.items())
              + f" upd/s over the rounds   [{load()}]", flush=True)
    return out


def d3rlpy_rates(args: argparse.Namespace) -> dict[str, float] | str:
    """``{"bcq/paper": ups, ...}`` from another venv's d3rlpy (``--d3rlpy-python`` or
    $D3RLPY_PYTHON; d3rlpy importable here is timed paired instead, :func:`paired_d3rlpy`),
    or the reason there are none."""
    python = args.d3rlpy_python or os.environ.get("D3RLPY_PYTHON")
    if not python:
        return ("d3rlpy is not importable here; pass --d3rlpy-python PATH (a venv with torch and d3rlpy, "
                "e.g. python3 -m venv /work/bench-venv && /work/bench-venv/bin/pip install torch==2.13.0 d3rlpy)")
    cmd = [python, os.path.abspath(__file__), "--d3rlpy-worker", "--threads", str(args.threads),
           "--seconds", str(args.seconds), "--presets", args.presets]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=1800)
    except (OSError, subprocess.SubprocessError) as e:
        err = getattr(e, "stderr", "") or ""
        return f"d3rlpy run with {python} failed: {e} {err.strip().splitlines()[-1:] if err else ''}"
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare_slices(sizes: list[int], members: list[int], seconds: float, repeats: int = 3) -> None:
    """CQL small's updates per CPU-second at each ``CPU_SLICE_BYTES``, alternated ``repeats``
    times in this process (the best of each): a ratio that a busy machine leaves fair."""
    from offshift.algos import common
    from offshift.algos.registry import Spaces

    mod, cfg = offshift_config("cql", "small", False)
    spaces = Spaces(obs_shape=(OBS_DIM,), discrete=False, action_dim=ACT_DIM, action_low=(-1.0,) * ACT_DIM,
                    action_high=(1.0,) * ACT_DIM)
    default = common.CPU_SLICE_BYTES
    try:
        for m in members:
            agent = mod.make(cfg, spaces, members=m, seed=0)
            data = batches(cfg.batch_size, m)
            best = dict.fromkeys(sizes, 0.0)
            for _ in range(repeats):
                for size in sizes:
                    common.CPU_SLICE_BYTES = size
                    r = rate(lambda i: agent.update(data[i % len(data)]), seconds)  # noqa: B023
                    best[size] = max(best[size], r / CPU_WALL[0])
            print(f"CQL small M={m}, updates per CPU-second by slice size: "
                  + ", ".join(f"{size >> 10} KiB {r:.1f}" for size, r in best.items()) + f"   [{load()}]")
    finally:
        common.CPU_SLICE_BYTES = default


# -- main -----------------------------------------------------------------------------------
# The speed issue's goals against d3rlpy: >= 2x at the paper preset; >= 3x at the small one (its
# JAX anchor's ratio there). Both sides do the same matmuls, so a goal whose rate needs more than
# the measured matmul peak by the analytic count cannot be met by any layout on this machine.
D3RLPY_GOALS = {"small": 3.0, "paper": 2.0}


def d3rlpy_goal_line(key: str, rate: float, peak: float) -> str:
    """d3rlpy's fraction of the matmul peak at ``key`` ("algo/preset", M = 1) and what the goal needs."""
    algo, preset = key.split("/")
    frac = update_flops(algo, preset, 1) * rate / peak
    goal = D3RLPY_GOALS[preset]
    return (f"  {'':<12} d3rlpy at {100 * frac:.1f}% of the matmul peak (analytic count): {goal:g}x d3rlpy would "
            f"need {100 * goal * frac:.0f}% of it")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads (the issue's reference figures: 2)")
    p.add_argument("--seconds", type=float, default=2.0, help="minimum time per measurement")
    p.add_argument("--members", type=int, default=6, help="sweep size for the batched-vs-single comparison")
    p.add_argument("--compile", action="store_true", help="also time offshift with compile=True")
    p.add_argument("--presets", default="paper,small", help="comma-separated presets to time")
    p.add_argument("--shapes", action="store_true", help="also time matmuls of the small presets' own shapes")
    p.add_argument("--skip-jax", action="store_true")
    p.add_argument("--jax-variant", default="s-c32", help="bench_jax's CQL critic variant (see bench_jax.py)")
    p.add_argument("--jax-rounds", type=int, default=3, help="alternating rounds of offshift and JAX (median)")
    p.add_argument("--skip-d3rlpy", action="store_true")
    p.add_argument("--d3rlpy-python", default=None, help="python of a venv with d3rlpy (else $D3RLPY_PYTHON)")
    p.add_argument("--d3rlpy-rounds", type=int, default=3,
                   help="alternating rounds of offshift and d3rlpy when d3rlpy is importable here (median)")
    p.add_argument("--d3rlpy-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--no-pin", action="store_true", help="with --threads 1, do not pin the process to one CPU")
    p.add_argument("--device", default="cpu", help="cuda: only the updates/s table, on the GPU")
    p.add_argument("--slices", default=None, metavar="KIB,KIB,...",
                   help="only compare CQL small's row-slice sizes (common.CPU_SLICE_BYTES, in KiB), alternated")
    p.add_argument("--tcmalloc", action="store_true", help=f"re-exec with LD_PRELOAD={TCMALLOC}")
    args = p.parse_args(argv)
    if args.tcmalloc:
        reexec_with_tcmalloc(__file__, argv)
    presets = args.presets.split(",")
    pinned = pin_to_one_cpu() if args.threads == 1 and not args.no_pin else None

    import torch

    torch.set_num_threads(args.threads)
    if args.d3rlpy_worker:
        keys = [f"{a}/{p_}" for a in ("bcq", "cql") for p_ in presets]
        print(json.dumps({k: d3rlpy_rate(*k.split("/"), args.seconds) for k in keys}))
        return

    if args.device != "cpu":
        print(f"torch {torch.__version__}, device {args.device} ({torch.cuda.get_device_name(args.device)})")
        for algo in ("bcq", "cql"):
            for preset in presets:
                r1 = offshift_rate(algo, preset, 1, args.seconds, device=args.device)
                rm = offshift_rate(algo, preset, args.members, args.seconds, device=args.device)
                print(f"{algo}/{preset:<6} {r1:8.1f} upd/s (M=1) {rm:8.1f} upd/s (M={args.members}): "
                      f"t(M)/t(1) = {r1 / rm:.2f}")
                if args.compile:
                    rc = offshift_rate(algo, preset, 1, args.seconds, compile=True, device=args.device)
                    print(f"{'':<12} compile=True M=1: {rc:.1f} upd/s, x{rc / r1:.2f} vs eager "
                          f"(first update {FIRST_CALL[0]:.1f} s)")
        return
    if args.slices:
        compare_slices([int(k) << 10 for k in args.slices.split(",")], [1, args.members], args.seconds)
        return
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.seconds:g} s per measurement, "
          f"Hopper-sized data (obs {OBS_DIM}, action {ACT_DIM}); {os.cpu_count()} cpus, "
          + (f"pinned to cpu {pinned}" if pinned is not None else "not pinned")
          + f", LD_PRELOAD={os.environ.get('LD_PRELOAD', '')!r}, {load()}")
    peak, peak_cpu = matmul_peaks()
    print(f"fp32 matmul peak (2048^3, best of 8): {peak / 1e9:.1f} GFLOP/s by wall time, "
          f"{peak_cpu / 1e9:.1f} per CPU-second   [{load()}]")
    if args.shapes:
        for name, r in shape_rates():
            print(f"  {name}: {r / 1e9:6.1f} GFLOP/s ({100 * r / peak:3.0f}% of the 2048^3 peak)")
        print(f"  [{load()}]")
    print()

    ours: dict[str, float] = {}
    ours_cpu: dict[str, float] = {}  # per CPU-second
    mm = args.members
    print(f"{'algo/preset':<12} {'upd/s M=1':>10} {f'upd/s M={mm}':>11} "
          f"{'s/1k upd M=1':>13} {f's/1k M={mm}':>10} {f'{mm} singles':>10} "
          f"{'t(M)/t(1)':>10} {f't(M)/{mm}t(1)':>11}")
    for algo in ("bcq", "cql"):
        for preset in presets:
            key = f"{algo}/{preset}"
            r1 = ours[key] = offshift_rate(algo, preset, 1, args.seconds)
            c1 = CPU_WALL[0]
            rm = ours[f"{key}/M={mm}"] = offshift_rate(algo, preset, mm, args.seconds)
            cm = CPU_WALL[0]
            ours_cpu[key], ours_cpu[f"{key}/M={mm}"] = r1 / c1, rm / cm
            t1, tm = 1000 / r1, 1000 / rm
            print(f"{key:<12} {r1:>10.1f} {rm:>11.1f} {t1:>13.2f} {tm:>10.2f} {mm * t1:>10.2f} "
                  f"{tm / t1:>10.2f} {tm / (mm * t1):>11.2f}   [cpu/wall {c1:.2f}, {cm:.2f}; {load()}]")
            if args.compile:  # the whole update as one graph
                for m, eager, eager_cpu in ((1, r1, r1 / c1), (mm, rm, rm / cm)):
                    rc = ours[f"{key}/compiled/M={m}"] = offshift_rate(algo, preset, m, args.seconds, compile=True)
                    ours_cpu[f"{key}/compiled/M={m}"] = rc / CPU_WALL[0]
                    print(f"{'':<12} compile=True M={m}: {rc:7.1f} upd/s, x{rc / eager:.2f} vs eager; per "
                          f"CPU-second x{rc / CPU_WALL[0] / eager_cpu:.2f}; first update (the compile) "
                          f"{FIRST_CALL[0]:.1f} s   [cpu/wall {CPU_WALL[0]:.2f}; {load()}]")

    print("\nanalytic matmul FLOPs per update (fwd 2mnk, bwd 2x) and offshift's fraction of the 2048^3 peak "
          "(by wall time; and per CPU-second against the per-CPU-second peak, the figure a busy machine keeps):")
    for algo in ("bcq", "cql"):
        for preset in presets:
            for m, key in ((1, f"{algo}/{preset}"), (mm, f"{algo}/{preset}/M={mm}")):
                f = update_flops(algo, preset, m)
                achieved = f * ours[key]
                print(f"  {algo.upper()} {preset:<5} M={m}: {f / 1e9:6.3f} GFLOP -> {achieved / 1e9:6.1f} GFLOP/s = "
                      f"{100 * achieved / peak:4.1f}% of peak; "
                      f"per CPU-second {100 * f * ours_cpu[key] / peak_cpu:4.1f}%")
    terms = cql_update_terms("small")
    tot = sum(terms.values())
    print("  CQL small M=1 by term: "
          + "; ".join(f"{k} {v / 1e6:.1f} M ({100 * v / tot:.0f}%)" for k, v in terms.items()))

    print()
    if args.skip_jax or "small" not in presets:
        print("JAX reference skipped")
    else:
        print(f"JAX reference (benchmarks/bench_jax.py, CQL variant {args.jax_variant}, one thread), "
              f"timed in {args.jax_rounds} alternating rounds with offshift (medians):")
        theirs_j = jax_rates([1, mm], args.seconds, args.jax_variant, args.jax_rounds, args.compile)
        if isinstance(theirs_j, str):
            print(f"JAX reference skipped: {theirs_j}")
        else:
            print("paired ratios:")
            for key, (med, per_cpu) in theirs_j.items():
                algo, preset, mtag = key.split("/")
                jk = next(k for k in med if k.startswith("jax"))
                r, f = med[jk], update_flops(algo, preset, int(mtag[2:]))
                for ok in [k for k in med if k.startswith("offshift")]:
                    print(f"  {key:<15} JAX {r:7.1f} upd/s ({100 * f * r / peak:4.1f}% of peak)   {ok:<17} "
                          f"{med[ok]:7.1f} ({100 * f * med[ok] / peak:4.1f}%)   offshift/JAX x{med[ok] / r:.2f}; "
                          f"per CPU-second x{per_cpu[ok] / per_cpu[jk]:.2f}")
            print(f"  [{load()}]")

    print()
    if args.skip_d3rlpy:
        print("d3rlpy comparison skipped (--skip-d3rlpy)")
        return
    try:
        import d3rlpy  # noqa: F401
    except ImportError:
        pass
    else:
        print(f"d3rlpy {d3rlpy.__version__} at identical hyper-parameters (same nets, batch, 10 sampled actions; "
              f"CQL with Lagrange, as offshift's presets), M = 1, {args.d3rlpy_rounds} alternating rounds "
              "with offshift (medians):")
        for key, med in paired_d3rlpy(args).items():
            print(f"  {key:<12} d3rlpy {med['d3rlpy']:7.1f} upd/s   "
                  + "   ".join(f"{k} {v:7.1f} (x{v / med['d3rlpy']:.2f})" for k, v in med.items() if k != "d3rlpy"))
            print(d3rlpy_goal_line(key, med["d3rlpy"], peak))
        print(f"  [{load()}]")
        return
    theirs = d3rlpy_rates(args)  # another venv's d3rlpy, timed after offshift (not paired)
    if isinstance(theirs, str):
        print(f"d3rlpy comparison skipped: {theirs}")
        return
    try:
        from d3rlpy import __version__ as d3_version
    except ImportError:
        d3_version = "(other venv)"
    print(f"d3rlpy {d3_version} at identical hyper-parameters "
          "(same nets, batch, 10 sampled actions; CQL with Lagrange, as offshift's presets):")
    for key, r in theirs.items():
        print(f"  {key:<12} d3rlpy {r:7.1f} upd/s   offshift {ours[key]:7.1f} upd/s   speed-up x{ours[key] / r:.2f}"
              f"   [{load()}]")
        print(d3rlpy_goal_line(key, r, peak))
        ck = f"{key}/compiled/M=1"
        if ck in ours:
            print(f"  {'':<12} offshift compile=True {ours[ck]:7.1f} upd/s   speed-up x{ours[ck] / r:.2f}")


if __name__ == "__main__":
    sys.exit(main())
