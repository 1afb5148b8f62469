"""CQL's whole update under ``torch.compile``: checked bitwise equal to ``CQL.update``, then timed.

    python benchmarks/bench_compile_cql.py                 # M = 1, 3 alternated rounds of 3 CPU-s
    python benchmarks/bench_compile_cql.py --members 6 --rounds 5

``CQL.update`` takes four backward passes (alpha, alpha', actor, critics), as rlkit does; under
``torch.compile`` the alpha and actor losses come out of one compiled graph and the second
backward fails ("backward through the graph a second time"). ``one_backward_update`` is the same
update with the two multipliers' gradients written in closed form (``-mean(log pi + target
entropy)`` for log alpha, ``-(1/2) sum(w*gap - tau) * alpha'`` inside the clamp for log alpha', the
products autograd would form, in its order) and one backward for the actor and both critics
(their graphs share no parameter). The script checks that it leaves every parameter, target and
optimizer state bitwise equal to ``CQL.update`` after four updates, then times, per CPU-second and
alternated in rounds: ``CQL.update``, the rewrite eager, and the rewrite compiled whole.
Measured here (CQL small, M = 1, load 2.2-2.7, 2026-12-16, two runs of 3 and 2 rounds): the
compiled rewrite 0.94-1.14x ``CQL.update`` per CPU-second, the eager rewrite 0.91-1.10x: no gain
beyond the noise, not adopted (see the README's benchmark section).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_offline as BO  # noqa: E402


def one_backward_update(agent: Any, batch: Any) -> None:
    """``agent.update(batch)`` (CQL, automatic entropy tuning and the Lagrange version on) with one backward."""
    import torch

    from offshift.algos import common as C
    from offshift.nets import soft_update

    cfg, m = agent.config, agent.members
    assert cfg.with_lagrange and cfg.automatic_entropy_tuning
    obs, actions, rewards, next_obs, not_done = C.batch_tensors(batch, agent.dtype, agent.device, m)
    b, k, g, a_dim = obs.shape[0], cfg.num_random, agent.generator, agent.act_dim
    eps_obs = C.randn((b, 1 + k, a_dim), g, obs)  # the same draws, in the same order, as CQL.update
    eps_next = C.randn((b, 1 + k, a_dim), g, obs)
    random_actions = C.uniform((b, k, a_dim), -agent.max_action, agent.max_action, g, obs)
    bc = agent.num_updates < cfg.policy_eval_start
    log_pi, value, curr_actions, curr_log_pi, _ = agent._policy_terms(agent.actor, agent.critic, obs, actions,
                                                                      eps_obs, bc=bc)
    agent.log_alpha.grad = -(log_pi.detach() + agent.target_entropy).mean(-1)  # d/dlog_alpha of the alpha loss
    agent.alpha_optimizer.step()
    alpha = agent.log_alpha.detach().exp()
    actor_loss = (alpha[:, None] * log_pi - value).mean(-1)
    with torch.no_grad():
        target_q, next_log_pi, next_actions, next_sample_log_pi = agent._next_policy_terms(
            agent.actor, agent.critic_target, next_obs, eps_next)
        if not cfg.deterministic_backup:
            target_q = target_q - alpha[:, None] * next_log_pi
        target = rewards + not_done * cfg.gamma * target_q
    td, gap, _ = agent._critic_terms(agent.critic, obs, actions, target, random_actions, agent.random_log_density,
                                     curr_actions, curr_log_pi, next_actions, next_sample_log_pi,
                                     temperature=cfg.temperature)
    cql = cfg.min_q_weight * gap
    with torch.no_grad():
        e = agent.log_alpha_prime.exp()
        alpha_prime = e.clamp(0.0, 1e6)
        s = (cql - cfg.lagrange_thresh).sum(0)
        agent.log_alpha_prime.grad = torch.where((e >= 0.0) & (e <= 1e6), -0.5 * s, torch.zeros_like(s)) * e
    agent.alpha_prime_optimizer.step()
    critic_loss = (td + alpha_prime * (cql - cfg.lagrange_thresh)).sum(0)
    agent.actor_optimizer.zero_grad(set_to_none=True)
    agent.critic_optimizer.zero_grad(set_to_none=True)
    (actor_loss.sum() + critic_loss.sum()).backward()
    agent.actor_optimizer.step()
    agent.critic_optimizer.step()
    soft_update(agent.critic_target, agent.critic, cfg.tau)
    agent.num_updates += 1


def tensors(state: Any) -> dict[str, Any]:
    """Every tensor of a nested state dict, by its flattened key."""
    import torch

    from offshift.data.minari_layout import flatten_dict

    return {key: v for key, v in flatten_dict(state).items() if torch.is_tensor(v)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--members", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=3.0, help="CPU-seconds per measurement")
    args = p.parse_args()
    BO.pin_to_one_cpu()
    import torch

    from offshift.algos.registry import Spaces

    torch.set_num_threads(1)
    mod, cfg = BO.offshift_config("cql", "small", False)
    spaces = Spaces(obs_shape=(BO.OBS_DIM,), discrete=False, action_dim=BO.ACT_DIM,
                    action_low=(-1.0,) * BO.ACT_DIM, action_high=(1.0,) * BO.ACT_DIM)
    ref, new = (mod.make(cfg, spaces, members=args.members, seed=0, device="cpu") for _ in range(2))
    data = BO.batches(cfg.batch_size, args.members)
    for i in range(4):
        ref.update(data[i])
        one_backward_update(new, data[i])
    a, b = tensors(ref.state_dict()), tensors(new.state_dict())
    unequal = [key for key in a if not torch.equal(a[key], b[key])]
    print(f"CQL small M={args.members}: one-backward rewrite bitwise equal to CQL.update after 4 updates: "
          f"{not unequal}" + (f" (differs: {', '.join(unequal[:5])})" if unequal else ""), flush=True)
    if unequal:
        sys.exit(1)
    compiled = torch.compile(lambda batch: one_backward_update(new, batch))
    t = time.perf_counter()
    for i in range(5):
        compiled(data[i % len(data)])
    print(f"compiled in {time.perf_counter() - t:.1f} s   [{BO.load()}]", flush=True)

    def per_cpu_second(step: Any) -> float:
        n, t0 = 0, time.process_time()
        while time.process_time() - t0 < args.seconds:
            step(data[n % len(data)])
            n += 1
        return n / (time.process_time() - t0)

    for r in range(args.rounds):
        old = per_cpu_second(ref.update)
        eager = per_cpu_second(lambda batch: one_backward_update(new, batch))
        comp = per_cpu_second(compiled)
        print(f"round {r}: CQL.update {old:.1f}, rewrite eager {eager:.1f}, rewrite compiled {comp:.1f} "
              f"upd per CPU-second (compiled / CQL.update x{comp / old:.2f})   [{BO.load()}]", flush=True)


if __name__ == "__main__":
    main()
