"""Throughput of the online algorithms: gradient updates/s and environment steps/s.

    python benchmarks/bench_online.py                 # CPU, one thread, the paper's sizes
    python benchmarks/bench_online.py --device cuda --threads 4
    python benchmarks/bench_online.py --compile       # also TD3, RRS, DQN and RND at compile=True

Measured, in one process so the ratios compare like with like:

* updates/s -- ``agent.update(buffer.sample(batch))`` on a buffer pre-filled with real
  transitions, at the authors' network sizes and batch sizes (TD3 256-256 / batch 256;
  DQN in-64-out / batch 64; RND 3x512). TD3 and RRS alternate in rounds so that machine noise
  hits both alike; the RRS/TD3 cost ratio is the ratio of their median time per update.
* env-steps/s -- ``collector.collect`` with the agent acting (exploration noise or
  epsilon-greedy, buffer insert included; warm-up excluded), without updates.

* matmul FLOPs -- for the TD3 family, the analytic matmul count of one update (forward 2*m*n*k,
  weight and input gradients as in ``bench_offline.py``; the actor's part divided by the policy
  delay), the rate it implies and its fraction of the measured single-thread matmul peak, and the
  RRS/TD3 ratio of the counts beside the measured one: on a compute-bound core the measured ratio
  cannot go far below the arithmetic one.

Hopper-v5 serves the TD3 family, MountainCar-v0 DQN and RND. Nothing here is a result to
quote without the machine it ran on: the script prints it.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from bench_offline import matmul_peak, mlp_pass_flops

from offshift.online import build

CASES = [
    # label, algo, env, overrides
    ("TD3", "td3", "Hopper-v5", {}),
    ("RRS K=3", "rrs", "Hopper-v5", {}),
    ("RRS K=7", "rrs", "Hopper-v5", {"num_critics": 7}),
    ("Ensemble", "ensemble-td3", "Hopper-v5", {}),
    ("Bootstrap", "bootstrapped-td3", "Hopper-v5", {}),
    ("DQN", "dqn", "MountainCar-v0", {}),
    ("RND", "rnd", "MountainCar-v0", {}),
]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def td3_update_flops(agent) -> float:
    """Matmul FLOPs of one TD3-family update, averaged over the policy delay (2 per multiply-add;
    elementwise work, Adam and the target averaging not counted).

    Per update: the target actor(s) at s' and the 2K target critics at (s', a'), forward; the 2K
    critics at (s, a), forward and weight gradients. Every ``policy_delay``-th update: the actor(s),
    forward and weight gradients, through the driving pair's Q1 (Bootstrapped: every head's own),
    forward and the input gradient down to the action."""
    cfg = agent.config
    b, heads, k = cfg.batch_size, agent.heads, agent.K
    actor = [agent.obs_dim, *cfg.hidden, agent.act_dim]
    critic = [agent.obs_dim + agent.act_dim, *cfg.hidden, 1]
    fwd = dict(weight_grads=False, input_grads=False, first_input_grad=False)
    every = (heads * mlp_pass_flops(actor, b, **fwd) + 2 * k * mlp_pass_flops(critic, b, **fwd)
             + 2 * k * mlp_pass_flops(critic, b, weight_grads=True, input_grads=False, first_input_grad=False))
    q1s = k if agent.bootstrapped else 1
    delayed = (heads * mlp_pass_flops(actor, b, weight_grads=True, input_grads=False, first_input_grad=False)
               + q1s * mlp_pass_flops(critic, b, weight_grads=False, input_grads=True, first_input_grad=True))
    return every + delayed / cfg.policy_delay


def setup(algo: str, env_id: str, overrides: dict, device: str, fill: int):
    s = build(algo, env_id, seed=0, device=device, buffer_size=fill, overrides={**overrides, "start_steps": fill})
    s.collector.collect(s.agent, s.buffer, fill)  # uniform random actions fill the buffer
    s.collector.random_steps = 0  # from here on the agent acts
    return s


def time_updates(s, n: int, device: torch.device) -> float:
    """Seconds per update (median of 5 blocks of n/5 updates)."""
    bs = s.config.batch_size
    for _ in range(10):  # warm-up (allocator, first kernels)
        s.agent.update(s.buffer.sample(bs))
    blocks = []
    for _ in range(5):
        _sync(device)
        t = time.perf_counter()
        for _ in range(max(1, n // 5)):
            s.agent.update(s.buffer.sample(bs))
        _sync(device)
        blocks.append((time.perf_counter() - t) / max(1, n // 5))
    return statistics.median(blocks)


def time_env_steps(s, n: int) -> float:
    s.collector.collect(s.agent, s.buffer, 10)
    t = time.perf_counter()
    s.collector.collect(s.agent, s.buffer, n)
    return (time.perf_counter() - t) / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--updates", type=int, default=300, help="timed updates per algorithm")
    p.add_argument("--env-steps", type=int, default=1000, help="timed env steps per algorithm")
    p.add_argument("--fill", type=int, default=5000, help="transitions collected before timing")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes of the evaluation-rate comparison")
    p.add_argument("--compile", action="store_true", help="also time TD3, RRS K=3, DQN and RND with compile=True")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    print(f"# offshift online throughput | torch {torch.__version__} | {platform.processor() or platform.machine()} "
          f"| device {device}{' ' + torch.cuda.get_device_name(device) if device.type == 'cuda' else ''} "
          f"| threads {torch.get_num_threads()}")
    setups = {label: setup(algo, env, ov, args.device, args.fill) for label, algo, env, ov in CASES}
    compiled = ({"TD3": "TD3 compiled", "RRS K=3": "RRS compiled", "DQN": "DQN compiled", "RND": "RND compiled"}
                if args.compile else {})
    compile_s = {}
    for label, name in compiled.items():
        algo, env, ov = next((a, e, o) for lab, a, e, o in CASES if lab == label)
        s = setups[name] = setup(algo, env, {**ov, "compile": True}, args.device, args.fill)
        t = time.perf_counter()
        for _ in range(2):  # its graphs (TD3: with and without the delayed actor step)
            s.agent.update(s.buffer.sample(s.config.batch_size))
        compile_s[name] = time.perf_counter() - t

    # TD3 and the K=3 arms alternate in rounds: the ratios are measured under the same conditions.
    rounds: dict[str, list[float]] = {"TD3": [], "RRS K=3": [], "Ensemble": [], "Bootstrap": []}
    for label, name in compiled.items():  # each compiled arm alternates with its eager one
        rounds.setdefault(label, [])
        rounds[name] = []
    for _ in range(3):
        for label in rounds:
            rounds[label].append(time_updates(setups[label], args.updates // 3, device))
    per_update = {label: statistics.median(v) for label, v in rounds.items()}
    for label in (x for x in ("RRS K=7", "DQN", "RND") if x not in rounds):  # measured alone
        per_update[label] = time_updates(setups[label], args.updates, device)

    print(f"{'algorithm':<10} {'env':<16} {'batch':>5} {'updates/s':>10} {'env-steps/s':>12}")
    for label, _algo, env, _ in CASES:
        s = setups[label]
        sps = 1.0 / time_env_steps(s, args.env_steps)
        print(f"{label:<10} {env:<16} {s.config.batch_size:>5} {1.0 / per_update[label]:>10.1f} {sps:>12.1f}")
    peak = matmul_peak() if device.type == "cpu" else float("nan")
    flops = {label: td3_update_flops(setups[label].agent) for label in ("TD3", "RRS K=3", "RRS K=7", "Ensemble",
                                                                        "Bootstrap")}
    print(f"matmul FLOPs of one update (analytic, the actor's part over the policy delay), the rate they imply "
          f"and their fraction of the single-thread matmul peak ({peak / 1e9:.1f} GFLOP/s, 2048^3 into a "
          f"preallocated output):")
    for label, f in flops.items():
        for name in (label, compiled.get(label)):
            if name is not None:
                rate = f / per_update[name]
                print(f"  {name:<12} {f / 1e6:7.1f} MFLOP/update  {rate / 1e9:6.1f} GFLOP/s  "
                      f"{rate / peak:6.1%} of peak")
    r3 = per_update["RRS K=3"] / per_update["TD3"]
    r7 = per_update["RRS K=7"] / per_update["TD3"]
    print(f"RRS K=3 / TD3 update cost: {r3:.2f}x (goal <= 1.8x); their matmul FLOPs: "
          f"{flops['RRS K=3'] / flops['TD3']:.2f}x")
    print(f"RRS K=7 / TD3 update cost: {r7:.2f}x")
    for label in ("Ensemble", "Bootstrap"):
        print(f"{label} (K=3) / TD3 update cost: {per_update[label] / per_update['TD3']:.2f}x")
    if compiled:
        for label, name in compiled.items():
            print(f"{label} compile=True: {1.0 / per_update[name]:.1f} updates/s, "
                  f"x{per_update[label] / per_update[name]:.2f} eager (alternated; its first two updates, the "
                  f"compile: {compile_s[name]:.1f} s)")
        both = per_update["RRS compiled"] / per_update["TD3 compiled"]
        print(f"RRS K=3 / TD3 update cost, both compiled: {both:.2f}x")
    first, kept, raw, made, mean_len = eval_vs_raw(setups["TD3"], args.eval_episodes)
    print(f"evaluation (Hopper-v5, TD3's greedy policy, {args.eval_episodes} episodes side by side, "
          f"mean length {mean_len:.0f} steps), against {raw:.0f} raw env.step/s (random actions, no policy, "
          f"envs made beforehand): later evaluations (envs kept by the Trainer's pool) {kept:.0f} env-steps/s, "
          f"{kept / raw:.0%} of the raw rate (goal >= 70%); a first evaluation (makes its envs) {first:.0f}/s, "
          f"{first / raw:.0%}, against {made:.0f}/s for the same envs made and stepped by hand: "
          f"{first / made:.0%}   [load {_load()}]")


def _load() -> str:
    import os

    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def eval_vs_raw(s, episodes: int, rounds: int = 3) -> tuple[float, float, float, float, float]:
    """The shared evaluator's env-steps/s against the raw step rate of the same envs.

    Returns ``(first, kept, raw, raw_with_construction, mean_episode_length)``, best of ``rounds``
    alternations. ``first``: an evaluation that makes its envs (a run's first); ``kept``: one on
    the envs an :class:`~offshift.evaluate.EnvPool` kept from the call before (every later
    evaluation of a Trainer). Raw: ``episodes`` plain Hopper-v5 envs made beforehand, stepped in
    turn with pre-drawn random actions (reset when an episode ends): ``env.step`` alone, no
    policy, no batching, no bookkeeping; ``raw_with_construction`` also pays for making those
    envs. With short episodes (an untrained policy falls in tens of steps) construction
    dominates both."""
    import gymnasium as gym
    import numpy as np

    from offshift.evaluate import EnvPool, evaluate

    env_id = "Hopper-v5"
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(256, 3)).astype(np.float32)
    best_first = best_kept = best_raw = best_made = 0.0
    mean_len = 0.0
    pool = EnvPool()
    try:
        for _ in range(rounds):
            t = time.perf_counter()
            res = evaluate(s.agent.act, env_id, episodes=episodes, seed=0)
            best_first = max(best_first, res.env_steps / (time.perf_counter() - t))
            evaluate(s.agent.act, env_id, episodes=episodes, seed=0, pool=pool)  # makes (or keeps) the pool's envs
            t = time.perf_counter()
            kept = evaluate(s.agent.act, env_id, episodes=episodes, seed=0, pool=pool)
            best_kept = max(best_kept, kept.env_steps / (time.perf_counter() - t))
            assert kept.returns == res.returns  # the same episodes on kept envs
            mean_len = res.env_steps / episodes
            n = max(2560, res.env_steps)
            t_make = time.perf_counter()
            envs = [gym.make(env_id) for _ in range(episodes)]
            try:
                for i, e in enumerate(envs):
                    e.reset(seed=i)
                t = time.perf_counter()
                for k in range(n):
                    e = envs[k % episodes]
                    _, _, term, trunc, _ = e.step(actions[k % len(actions)])
                    if term or trunc:
                        e.reset()
                t_end = time.perf_counter()
            finally:
                for e in envs:
                    e.close()
            best_raw = max(best_raw, n / (t_end - t))
            # the same construction, spread over the evaluator's own number of steps
            best_made = max(best_made, res.env_steps / ((t - t_make) + res.env_steps * (t_end - t) / n))
    finally:
        pool.close()
    return best_first, best_kept, best_raw, best_made, mean_len


if __name__ == "__main__":
    main()
