"""A jit-compiled JAX reference of offshift's BCQ and CQL updates, checked equal, timed side by side.

    python benchmarks/bench_jax.py                      # check (float64 and float32), then time
    python benchmarks/bench_jax.py --check-only
    python benchmarks/bench_jax.py --tcmalloc           # re-exec under LD_PRELOAD=libtcmalloc_minimal
    python benchmarks/bench_jax.py --cql-variants c1,c4,s-c1,s-c8 --members 1,6 --seconds 3

JAX is a benchmark-only dependency (never one of offshift):
``pip install jax jaxlib`` (this Python 3.11 venv resolves jax/jaxlib 0.10.2, CPU).

What it is. The ``small`` preset of each algorithm as the leaderboards run it
(``leaderboards/offline-repro-small/spec.toml``: BCQ 2x64 actor/critics and a 2x128 VAE;
CQL the reward-shifting release's Lagrange CQL, 3x64 policy and critics, rlkit init),
written as plain functions of one member, ``jax.vmap`` over the M members, and one
``jax.jit`` over the whole update: losses, gradients, every Adam step (torch's Adam formula)
and the Polyak target update; state buffers are donated. CQL is the post-warm-up update
(``policy_eval_start=0``), as ``bench_offline.py`` times it; ``--check`` also checks the BC
warm-up branch.

The check. Build offshift's agent, copy its initial weights into the JAX state, run
``agent.update(batch)`` and the JAX update on the same minibatch and the same noise (the
noise offshift draws from its torch generator is re-drawn from a copy of that generator's
state and passed in), three updates in a row (so Adam's moments and step count are
exercised), and print the largest absolute difference over every parameter, target and
multiplier, in float64 and in float32. Every CQL variant timed is checked.

CQL critic variants (``--cql-variants``), all the same numbers:
``c<n>`` the 1+3K sampled-action rows of the critic in n chunks of states (``lax.map``:
each chunk's activations stay cache-sized, forward and backward);
``t-`` prefix: the critic rows' weight gradients as ``x^T @ g`` on a materialised ``x^T``
(a custom_vjp: this jaxlib's XLA:CPU runs the transposed-operand contraction ~3x slower);
``s-`` prefix: the first critic layer takes the observation part once per state and the
action part per row (``obs @ W_o`` broadcast + ``acts @ W_a``) instead of a concatenated
``[B, 1+3K, O+A]`` input; ``u-`` prefix: chunks as an unrolled Python loop instead of lax.map.

Timing: one thread for both (``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1``, ``torch.set_num_threads(1)``) and the whole process pinned
to one CPU (``--no-pin`` to not: jaxlib otherwise runs the update on worker threads and gets
1.2-1.3 cores), offshift's update and the
JAX update alternated in rounds in the same process on the same pre-sampled minibatches,
median of the rounds; every JAX step is waited for (``block_until_ready``). Each figure is
printed with ``os.getloadavg()`` and the process's CPU-time / wall-time ratio (1.0 = one
busy core; well below 1 = the process was descheduled, i.e. a busy machine).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

# One thread for XLA: must be set before jax is imported.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_offline as BO  # noqa: E402  (offshift side: configs, batches, rate, FLOP counts)

# ... and one core: the flags above leave jaxlib's CPU client running the update on worker
# threads of its own (1.2-1.3 CPU-s per s measured without this). Pinned before jax or torch
# start a thread, so that every thread inherits it (see BO.pin_to_one_cpu).
PINNED = None if "--no-pin" in sys.argv else BO.pin_to_one_cpu()

OBS_DIM, ACT_DIM = BO.OBS_DIM, BO.ACT_DIM
TCMALLOC = BO.TCMALLOC


def load() -> str:
    l1, l5, l15 = os.getloadavg()
    return f"load {l1:.2f}/{l5:.2f}/{l15:.2f}"


# =========================================================================================
# JAX: shared pieces
# =========================================================================================
def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 for the check; timing uses float32 arrays
    return jax


jax = _jax()
import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

LOG2 = math.log(2.0)
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def softplus(x):
    """torch.nn.functional.softplus (beta 1, threshold 20)."""
    return jnp.where(x > 20.0, x, jnp.log1p(jnp.exp(jnp.minimum(x, 20.0))))


def mlp(params, x):
    """``params``: list of ``(W [in, out], b [out])``; ReLU between layers."""
    for w, b in params[:-1]:
        x = jax.nn.relu(x @ w + b)
    w, b = params[-1]
    return x @ w + b


@jax.custom_vjp
def dense_t(x, w, b):
    """``x @ w + b`` whose weight gradient contracts a materialised ``x^T`` (``[in, rows] @ [rows, out]``):
    this jaxlib's XLA:CPU runs the ``[rows, in]^T @ [rows, out]`` contraction ~3x below its plain GEMM rate."""
    return x @ w + b


def _dense_t_fwd(x, w, b):
    return x @ w + b, (x, w)


def _dense_t_bwd(res, g):
    x, w = res
    x2, g2 = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])
    xt = lax.optimization_barrier(jnp.swapaxes(x2, 0, 1))  # keep XLA from folding the transpose into the dot
    return g @ w.T, xt @ g2, g2.sum(0)


dense_t.defvjp(_dense_t_fwd, _dense_t_bwd)


def mlp_t(params, x):
    for w, b in params[:-1]:
        x = jax.nn.relu(dense_t(x, w, b))
    w, b = params[-1]
    return dense_t(x, w, b)


def twin(params, x):
    """Twin critic: params with a leading axis of 2 (Q1, Q2), one input -> ``[2, ..., 1]``."""
    return jax.vmap(mlp, in_axes=(0, None))(params, x)


def adam(params, grads, m, v, t, lr, b1=0.9, b2=0.999, eps=1e-8):
    """torch.optim.Adam's formula (lerp of the first moment, sqrt(v)/sqrt(bc2) + eps), ``t`` the 1-based step."""
    tm = jax.tree_util.tree_map
    m = tm(lambda m_, g: m_ + (g - m_) * (1 - b1), m, grads)
    v = tm(lambda v_, g: v_ * b2 + (1 - b2) * g * g, v, grads)
    t = t.astype(jnp.float64) if t.dtype == jnp.int64 else t
    bc1 = 1 - b1**t
    bc2_sqrt = jnp.sqrt(1 - b2**t)
    step = lr / bc1

    def upd(p, m_, v_):
        return p - (step * m_ / (jnp.sqrt(v_) / bc2_sqrt + eps)).astype(p.dtype)

    return tm(upd, params, m, v), m, v


def zeros_like(tree):
    return jax.tree_util.tree_map(jnp.zeros_like, tree)


def lerp(target, source, tau):
    return jax.tree_util.tree_map(lambda t, s: t + tau * (s - t), target, source)


def log_one_minus_tanh_sq(u):
    return 2.0 * (LOG2 - u - softplus(-2.0 * u))


def tanh_gaussian_sample(mean, log_std, eps, max_action):
    u = mean + jnp.exp(log_std) * eps
    lp = -0.5 * eps**2 - log_std - HALF_LOG_2PI
    lp = lp - log_one_minus_tanh_sq(u) - math.log(max_action)
    return max_action * jnp.tanh(u), lp.sum(-1)


def tanh_gaussian_log_prob(mean, log_std, actions, max_action):
    x = jnp.clip(actions / max_action, -1.0 + 1e-6, 1.0 - 1e-6)
    u = jnp.arctanh(x)
    mean = jnp.clip(mean, -9.0, 9.0)
    z = (u - mean) * jnp.exp(-log_std)
    lp = -0.5 * z**2 - log_std - HALF_LOG_2PI
    lp = lp - log_one_minus_tanh_sq(u) - math.log(max_action)
    return lp.sum(-1)


# =========================================================================================
# CQL (Lagrange, min_q_version 3, deterministic backup, automatic entropy tuning)
# =========================================================================================
def cql_hparams(cfg, max_action: float = 1.0) -> dict[str, Any]:
    return dict(
        actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, alpha_lr=cfg.alpha_lr or cfg.actor_lr,
        alpha_prime_lr=cfg.alpha_prime_lr or cfg.critic_lr, gamma=cfg.gamma, tau=cfg.tau,
        min_q_weight=cfg.min_q_weight, k=cfg.num_random, temperature=cfg.temperature,
        with_lagrange=cfg.with_lagrange, lagrange_thresh=cfg.lagrange_thresh,
        target_entropy=float(cfg.target_entropy if cfg.target_entropy is not None else -ACT_DIM),
        max_action=max_action, random_log_density=-ACT_DIM * math.log(2.0 * max_action),
        deterministic_backup=cfg.deterministic_backup, auto_alpha=cfg.automatic_entropy_tuning,
    )


def parse_variant(v: str) -> dict[str, Any]:
    """``[s-][u-][t-]c<n>`` -> ``{split, unroll, transposed_dw, chunks}``."""
    parts = v.split("-")
    out = dict(split="s" in parts[:-1], unroll="u" in parts[:-1], tdw="t" in parts[:-1],
               chunks=int(parts[-1].lstrip("c")))
    assert parts[-1].startswith("c") and out["chunks"] >= 1, v
    return out


def critic_rows(cp, obs, acts, *, split: bool, tdw: bool = False):
    """Both critics at ``obs [b, O]`` x ``acts [b, R, A]`` -> ``[2, b, R]``."""
    b, r, a = acts.shape
    net = mlp_t if tdw else mlp
    if not split:
        x = jnp.concatenate([jnp.broadcast_to(obs[:, None], (b, r, obs.shape[-1])), acts], -1)
        return jax.vmap(net, in_axes=(0, None))(cp, x.reshape(b * r, -1))[..., 0].reshape(2, b, r)

    def one(params):
        (w1, b1), rest = params[0], params[1:]
        o = obs.shape[-1]
        zero = jnp.zeros_like(b1)
        ha = dense_t(acts.reshape(b * r, a), w1[o:], zero).reshape(b, r, -1) if tdw else acts @ w1[o:]
        h = (obs @ w1[:o])[:, None, :] + ha + b1  # [b, R, h]
        h = jax.nn.relu(h).reshape(b * r, -1)
        return (net(rest, h)[..., 0] if rest else h[..., 0]).reshape(b, r)

    return jax.vmap(one)(cp)


def critic_rows_chunked(cp, obs, acts, *, split: bool, chunks: int, unroll: bool, tdw: bool = False):
    critic_rows_ = partial(critic_rows, tdw=tdw)
    if chunks == 1:
        return critic_rows_(cp, obs, acts, split=split)
    b = obs.shape[0]
    assert b % chunks == 0, (b, chunks)
    if unroll:
        outs = [critic_rows_(cp, o, a, split=split)
                for o, a in zip(jnp.split(obs, chunks), jnp.split(acts, chunks))]
        return jnp.concatenate(outs, axis=1)
    os_ = obs.reshape(chunks, b // chunks, obs.shape[-1])
    as_ = acts.reshape(chunks, b // chunks, *acts.shape[1:])
    q = lax.map(lambda oa: critic_rows_(cp, oa[0], oa[1], split=split), (os_, as_))  # [n, 2, b/n, R]
    return jnp.moveaxis(q, 0, 1).reshape(2, b, acts.shape[1])


def cql_member(p, opt, t, obs, act, rew, next_obs, not_done, eps_obs, eps_next, rand_act,
               *, hp, bc: bool, variant: dict[str, Any]):
    """One member's CQL update. ``p``: actor, critic (twin-stacked), critic_target, log_alpha,
    log_alpha_prime; ``opt``: Adam (m, v) per optimiser. Returns (p, opt, metrics)."""
    A, mx = ACT_DIM, hp["max_action"]

    def actor_out(ap, o):
        out = mlp(ap, o)
        return out[..., :A], jnp.clip(out[..., A:], -5.0, 2.0)

    critic_sg = lax.stop_gradient(p["critic"])

    # -- policy (value through detached critic weights), with alpha stepped inside ------------
    def policy_loss(ap):
        mean, log_std = actor_out(ap, obs)
        a_new, log_pi = tanh_gaussian_sample(mean, log_std, eps_obs[:, 0], mx)
        if bc:
            value = tanh_gaussian_log_prob(mean, log_std, act, mx)
        else:
            value = twin(critic_sg, jnp.concatenate([obs, a_new], -1))[..., 0].min(0)
        if hp["auto_alpha"]:
            g_alpha = -(lax.stop_gradient(log_pi) + hp["target_entropy"]).mean()
            la, ma, va = adam(p["log_alpha"], g_alpha, opt["log_alpha"][0], opt["log_alpha"][1], t, hp["alpha_lr"])
            alpha = jnp.exp(la)
        else:
            la, ma, va = p["log_alpha"], *opt["log_alpha"]
            alpha = jnp.ones_like(p["log_alpha"])
        loss = (lax.stop_gradient(alpha) * log_pi - value).mean()
        samples, sample_lp = tanh_gaussian_sample(lax.stop_gradient(mean)[:, None], lax.stop_gradient(log_std)[:, None],
                                                  eps_obs[:, 1:], mx)
        return loss, (la, ma, va, alpha, log_pi, samples, sample_lp)

    (actor_loss, (la, ma, va, alpha, log_pi, curr, curr_lp)), g_actor = jax.value_and_grad(
        policy_loss, has_aux=True)(p["actor"])

    # -- target and next-policy samples (no gradient) ----------------------------------------
    mean_n, log_std_n = actor_out(p["actor"], next_obs)
    a_n, lp_n = tanh_gaussian_sample(mean_n[:, None], log_std_n[:, None], eps_next, mx)  # [B,1+K,A], [B,1+K]
    target_q = twin(p["critic_target"], jnp.concatenate([next_obs, a_n[:, 0]], -1))[..., 0].min(0)
    if not hp["deterministic_backup"]:
        target_q = target_q - alpha * lp_n[:, 0]
    target = lax.stop_gradient(rew + not_done * hp["gamma"] * target_q)
    next_a, next_lp = a_n[:, 1:], lp_n[:, 1:]

    # -- critics -------------------------------------------------------------------------------
    b, k = obs.shape[0], hp["k"]
    acts = jnp.concatenate([act[:, None], rand_act, curr, next_a], axis=1)  # [B, 1+3K, A]
    log_density = jnp.concatenate([jnp.full((b, k), hp["random_log_density"], dtype=obs.dtype), curr_lp, next_lp], 1)
    alpha_prime = jnp.clip(jnp.exp(p["log_alpha_prime"]), 0.0, 1e6)

    def critic_loss(cp):
        q = critic_rows_chunked(cp, obs, acts, split=variant["split"], chunks=variant["chunks"],
                                unroll=variant["unroll"], tdw=variant["tdw"])  # [2, B, 1+3K]
        q_data = q[..., 0]
        T = hp["temperature"]
        lse = T * jax.nn.logsumexp((q[..., 1:] - log_density[None]) / T, axis=-1)
        gap = (lse - q_data).mean(-1)  # [2]
        td = ((q_data - target[None]) ** 2).mean(-1)  # [2]
        cql = hp["min_q_weight"] * gap
        if hp["with_lagrange"]:
            cql = lax.stop_gradient(alpha_prime) * (cql - hp["lagrange_thresh"])
        return (td + cql).sum(), (td, gap, q_data)

    (c_loss, (td, gap, q_data)), g_critic = jax.value_and_grad(critic_loss, has_aux=True)(p["critic"])

    new_p = dict(p, log_alpha=la)
    new_opt = dict(opt, log_alpha=(ma, va))
    if hp["with_lagrange"]:
        cql_d = lax.stop_gradient(hp["min_q_weight"] * gap)
        g_lap = jax.grad(lambda lap: -0.5 * (jnp.clip(jnp.exp(lap), 0.0, 1e6) * (cql_d - hp["lagrange_thresh"]).sum()))(
            p["log_alpha_prime"])
        new_p["log_alpha_prime"], *mv = adam(p["log_alpha_prime"], g_lap, *opt["log_alpha_prime"], t,
                                             hp["alpha_prime_lr"])
        new_opt["log_alpha_prime"] = tuple(mv)
    new_p["actor"], *mv = adam(p["actor"], g_actor, *opt["actor"], t, hp["actor_lr"])
    new_opt["actor"] = tuple(mv)
    new_p["critic"], *mv = adam(p["critic"], g_critic, *opt["critic"], t, hp["critic_lr"])
    new_opt["critic"] = tuple(mv)
    new_p["critic_target"] = lerp(p["critic_target"], new_p["critic"], hp["tau"])
    metrics = dict(critic_loss=c_loss / 2, actor_loss=actor_loss, q_mean=q_data.mean(), alpha=alpha,
                   cql_gap=gap.mean(), log_pi=log_pi.mean())
    return new_p, new_opt, metrics


def cql_step(state, batch, noise, *, hp, bc: bool, variant):
    """Vectorised over members. ``state = (p, opt, t)``; ``batch = (obs, act, rew [M,B], next_obs, not_done)``;
    ``noise = (eps_obs [B,1+K,A], eps_next [B,1+K,A], rand_act [B,K,A])`` shared by every member."""
    p, opt, t = state
    obs, act, rew, next_obs, not_done = batch
    t = t + 1
    f = partial(cql_member, hp=hp, bc=bc, variant=variant)
    p, opt, metrics = jax.vmap(f, in_axes=(0, 0, None, None, None, 0, None, None, None, None, None))(
        p, opt, t, obs, act, rew, next_obs, not_done, *noise)
    return (p, opt, t), metrics


def cql_noise(key, b, k, dtype, max_action=1.0):
    k1, k2, k3 = jax.random.split(key, 3)
    return (jax.random.normal(k1, (b, 1 + k, ACT_DIM), dtype), jax.random.normal(k2, (b, 1 + k, ACT_DIM), dtype),
            jax.random.uniform(k3, (b, k, ACT_DIM), dtype, -max_action, max_action))


# =========================================================================================
# BCQ
# =========================================================================================
def bcq_hparams(cfg, max_action: float = 1.0) -> dict[str, Any]:
    return dict(actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, vae_lr=cfg.vae_lr, gamma=cfg.gamma, tau=cfg.tau,
                lmbda=cfg.lmbda, phi=cfg.phi, n=cfg.num_sampled_actions, kl_weight=cfg.kl_weight,
                log_std_min=cfg.log_std_min, log_std_max=cfg.log_std_max, latent_clip=cfg.latent_clip,
                latent=cfg.latent_dim or 2 * ACT_DIM, max_action=max_action)


def bcq_decode(dec, obs, z, mx):
    return mx * jnp.tanh(mlp(dec, jnp.concatenate([obs, z], -1)))


def bcq_perturb(actor, obs, a, phi, mx):
    return jnp.clip(a + phi * mx * jnp.tanh(mlp(actor, jnp.concatenate([obs, a], -1))), -mx, mx)


def bcq_member(p, opt, t, decoder, obs, act, rew, next_obs, not_done, z_target, z_actor, *, hp):
    """One member's critic and actor steps and target updates (the VAE is shared: see bcq_step)."""
    mx, phi = hp["max_action"], hp["phi"]
    b, n, _ = z_target.shape
    rep = jnp.repeat(next_obs, n, axis=0)  # [B*n, O], row b*n + j
    sampled = bcq_decode(decoder, rep, z_target.reshape(b * n, -1), mx)
    a = bcq_perturb(p["actor_target"], rep, sampled, phi, mx)
    q = twin(p["critic_target"], jnp.concatenate([rep, a], -1))[..., 0]  # [2, B*n]
    q = hp["lmbda"] * q.min(0) + (1 - hp["lmbda"]) * q.max(0)
    target = lax.stop_gradient(rew + not_done * hp["gamma"] * q.reshape(b, n).max(-1))

    def critic_loss(cp):
        q = twin(cp, jnp.concatenate([obs, act], -1))[..., 0]  # [2, B]
        return ((q - target[None]) ** 2).mean(-1).sum(), q[0]

    (c_loss, q1), g = jax.value_and_grad(critic_loss, has_aux=True)(p["critic"])
    new_p, new_opt = dict(p), dict(opt)
    new_p["critic"], *mv = adam(p["critic"], g, *opt["critic"], t, hp["critic_lr"])
    new_opt["critic"] = tuple(mv)

    sampled = lax.stop_gradient(bcq_decode(decoder, obs, z_actor, mx))
    critic_sg = lax.stop_gradient(new_p["critic"])
    q1_params = jax.tree_util.tree_map(lambda x: x[0], critic_sg)

    def actor_loss(ap):
        a = bcq_perturb(ap, obs, sampled, phi, mx)
        return -mlp(q1_params, jnp.concatenate([obs, a], -1)).mean()

    a_loss, g = jax.value_and_grad(actor_loss)(p["actor"])
    new_p["actor"], *mv = adam(p["actor"], g, *opt["actor"], t, hp["actor_lr"])
    new_opt["actor"] = tuple(mv)
    new_p["critic_target"] = lerp(p["critic_target"], new_p["critic"], hp["tau"])
    new_p["actor_target"] = lerp(p["actor_target"], new_p["actor"], hp["tau"])
    return new_p, new_opt, dict(critic_loss=c_loss, actor_loss=a_loss, q_mean=q1.mean(), target_mean=target.mean())


def bcq_step(state, batch, noise, *, hp):
    """``state = (vae (enc, dec), vae_opt, p, opt, t)``; ``noise = (eps [B,L], z_target [B,n,L], z_actor [B,L])``
    (z's already clipped)."""
    vae, vae_opt, p, opt, t = state
    obs, act, rew, next_obs, not_done = batch
    eps, z_target, z_actor = noise
    t = t + 1
    mx, L = hp["max_action"], hp["latent"]

    def vae_loss(v):
        enc, dec = v
        h = mlp(enc, jnp.concatenate([obs, act], -1))
        mean, log_std = h[..., :L], jnp.clip(h[..., L:], hp["log_std_min"], hp["log_std_max"])
        std = jnp.exp(log_std)
        z = mean + std * eps
        recon = bcq_decode(dec, obs, z, mx)
        recon_loss = ((recon - act) ** 2).mean()
        kl = -0.5 * (1 + 2 * log_std - mean**2 - std**2).mean()
        return recon_loss + hp["kl_weight"] * kl

    v_loss, g = jax.value_and_grad(vae_loss)(vae)
    vae, *vae_opt = adam(vae, g, *vae_opt, t, hp["vae_lr"])
    f = partial(bcq_member, hp=hp)
    p, opt, metrics = jax.vmap(f, in_axes=(0, 0, None, None, None, None, 0, None, None, None, None))(
        p, opt, t, vae[1], obs, act, rew, next_obs, not_done, z_target, z_actor)
    metrics["vae_loss"] = v_loss
    return (vae, tuple(vae_opt), p, opt, t), metrics


def bcq_noise(key, b, hp, dtype):
    k1, k2, k3 = jax.random.split(key, 3)
    c, L = hp["latent_clip"], hp["latent"]
    return (jax.random.normal(k1, (b, L), dtype), jnp.clip(jax.random.normal(k2, (b, hp["n"], L), dtype), -c, c),
            jnp.clip(jax.random.normal(k3, (b, L), dtype), -c, c))


# =========================================================================================
# offshift <-> JAX state
# =========================================================================================
def _np(t):
    return t.detach().cpu().numpy()


def mlp_params(net, twin_members: int | None = None, single: bool = False):
    """A VectorizedMLP's layers -> list of (W, b), member axis first; ``twin_members``: the
    ``[2M, ...]`` twin layout -> ``[M, 2, ...]``; ``single``: drop a member axis of 1."""
    out = []
    for layer in net.layers:
        w, b = _np(layer.weight), _np(layer.bias)[:, 0]
        if twin_members is not None:
            m = twin_members
            w = w.reshape(2, m, *w.shape[1:]).swapaxes(0, 1)
            b = b.reshape(2, m, *b.shape[1:]).swapaxes(0, 1)
        if single:
            w, b = w[0], b[0]
        out.append((jnp.asarray(w), jnp.asarray(b)))
    return out


def cql_state_from(agent):
    m = agent.members
    p = dict(actor=mlp_params(agent.actor.net), critic=mlp_params(agent.critic, m),
             critic_target=mlp_params(agent.critic_target, m),
             log_alpha=jnp.asarray(_np(agent.log_alpha)), log_alpha_prime=jnp.asarray(_np(agent.log_alpha_prime)))
    opt = {k: (zeros_like(p[k]), zeros_like(p[k])) for k in ("actor", "critic", "log_alpha", "log_alpha_prime")}
    return p, opt, jnp.asarray(0, dtype=jnp.int64)


def cql_offshift_params(agent):
    m = agent.members
    return dict(actor=mlp_params(agent.actor.net), critic=mlp_params(agent.critic, m),
                critic_target=mlp_params(agent.critic_target, m),
                log_alpha=jnp.asarray(_np(agent.log_alpha)), log_alpha_prime=jnp.asarray(_np(agent.log_alpha_prime)))


def bcq_state_from(agent):
    m = agent.members
    vae = (mlp_params(agent.encoder, single=True), mlp_params(agent.decoder, single=True))
    p = dict(actor=mlp_params(agent.actor), actor_target=mlp_params(agent.actor_target),
             critic=mlp_params(agent.critic, m), critic_target=mlp_params(agent.critic_target, m))
    opt = {k: (zeros_like(p[k]), zeros_like(p[k])) for k in ("actor", "critic")}
    return vae, (zeros_like(vae), zeros_like(vae)), p, opt, jnp.asarray(0, dtype=jnp.int64)


def bcq_offshift_params(agent):
    vae, _, p, _, _ = bcq_state_from(agent)
    return dict(vae=vae, **p)


def batch_arrays(batch, dtype):
    f = lambda t: jnp.asarray(_np(t).astype(dtype))  # noqa: E731
    return (f(batch.observations), f(batch.actions), f(batch.rewards.T), f(batch.next_observations),
            f(1.0 - batch.terminations))


def max_diff(a, b) -> float:
    leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x, y: jnp.max(jnp.abs(x - y)), a, b))
    return float(max(leaves))


def max_abs(a) -> float:
    return float(max(jnp.max(jnp.abs(x)) for x in jax.tree_util.tree_leaves(a)))


# =========================================================================================
# the check
# =========================================================================================
def _agent(algo: str, members: int, dtype, bc: bool = False, seed: int = 0):
    import torch

    from offshift.algos.registry import Spaces

    mod, cfg = BO.offshift_config(algo, "small", False)
    if algo == "cql" and bc:
        cfg = mod.Config(**{**mod.PRESETS["small"], "policy_eval_start": 10**6, "policy_eval_fraction": None})
    spaces = Spaces(obs_shape=(OBS_DIM,), discrete=False, action_dim=ACT_DIM, action_low=(-1.0,) * ACT_DIM,
                    action_high=(1.0,) * ACT_DIM)
    return mod.make(cfg, spaces, members=members, seed=seed, dtype=dtype), cfg, torch


def offshift_cql_noise(agent, b, torch):
    """The noise ``agent.update`` will draw next, re-drawn from a copy of its generator's state."""
    g = torch.Generator().manual_seed(0)
    g.set_state(agent.generator.get_state())
    k, dt = agent.config.num_random, agent.dtype
    e1 = torch.randn((b, 1 + k, ACT_DIM), generator=g, dtype=dt)
    e2 = torch.randn((b, 1 + k, ACT_DIM), generator=g, dtype=dt)
    u = torch.rand((b, k, ACT_DIM), generator=g, dtype=dt) * 2.0 + -1.0
    return tuple(jnp.asarray(_np(x)) for x in (e1, e2, u))


def offshift_bcq_noise(agent, b, torch):
    g = torch.Generator().manual_seed(0)
    g.set_state(agent.generator.get_state())
    cfg, dt, lat = agent.config, agent.dtype, agent.latent_dim
    eps = torch.randn((b, lat), generator=g, dtype=dt)
    zt = torch.randn((b, cfg.num_sampled_actions, lat), generator=g, dtype=dt).clamp(-cfg.latent_clip, cfg.latent_clip)
    za = torch.randn((b, lat), generator=g, dtype=dt).clamp(-cfg.latent_clip, cfg.latent_clip)
    return tuple(jnp.asarray(_np(x)) for x in (eps, zt, za))


def check(algo: str, members: int, dtype_name: str, *, variant: str = "c1", bc: bool = False, updates: int = 3):
    """Max |offshift - JAX| over all parameters after each of ``updates`` updates (and the max |param|)."""
    import torch

    tdt = {"float64": torch.float64, "float32": torch.float32}[dtype_name]
    agent, cfg, _ = _agent(algo, members, tdt, bc=bc)
    data = BO.batches(cfg.batch_size, members)
    if algo == "cql":
        state = cql_state_from(agent)
        step = jax.jit(partial(cql_step, hp=cql_hparams(cfg), bc=bc, variant=parse_variant(variant)))
        get, noise_of = cql_offshift_params, offshift_cql_noise
        jp = lambda s: s[0]  # noqa: E731
    else:
        state = bcq_state_from(agent)
        step = jax.jit(partial(bcq_step, hp=bcq_hparams(cfg)))
        get, noise_of = bcq_offshift_params, offshift_bcq_noise
        jp = lambda s: dict(vae=s[0], **s[2])  # noqa: E731
    diffs = []
    for i in range(updates):
        batch = data[i]
        noise = noise_of(agent, cfg.batch_size, torch)
        agent.update(batch)
        state, _ = step(state, batch_arrays(batch, dtype_name), noise)
        diffs.append(max_diff(get(agent), jp(state)))
    return diffs, max_abs(jp(state))


# =========================================================================================
# timing
# =========================================================================================
class Meter:
    """Calls/s of ``step`` over at least ``seconds``, with the CPU/wall ratio and the load."""

    def __init__(self, step: Callable[[int], Any], warmup: int = 5):
        self.step, self.i = step, 0
        for _ in range(warmup):
            self._call()

    def _call(self):
        self.step(self.i)
        self.i += 1

    def measure(self, seconds: float) -> tuple[float, float]:
        n, w0, c0 = 0, time.perf_counter(), time.process_time()
        while True:
            self._call()
            n += 1
            w = time.perf_counter() - w0
            if w >= seconds and n >= 3:
                return n / w, (time.process_time() - c0) / w


def offshift_meter(algo: str, members: int, compile: bool = False) -> Meter:
    return Meter(BO.offshift_step(*BO.offshift_agent(algo, "small", members, compile)))


def jax_meter(algo: str, members: int, variant: str = "c1") -> Meter:
    import torch

    agent, cfg, _ = _agent(algo, members, torch.float32)
    data = [batch_arrays(b, "float32") for b in BO.batches(cfg.batch_size, members)]
    if algo == "cql":
        hp, var = cql_hparams(cfg), parse_variant(variant)
        state0 = cql_state_from(agent)

        def full(s, batch):
            (st, key) = s
            key, sub = jax.random.split(key)
            st, metrics = cql_step(st, batch, cql_noise(sub, cfg.batch_size, cfg.num_random, jnp.float32),
                                   hp=hp, bc=False, variant=var)
            return (st, key), metrics
    else:
        hp = bcq_hparams(cfg)
        state0 = bcq_state_from(agent)

        def full(s, batch):
            (st, key) = s
            key, sub = jax.random.split(key)
            st, metrics = bcq_step(st, batch, bcq_noise(sub, cfg.batch_size, hp, jnp.float32), hp=hp)
            return (st, key), metrics

    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(state0) if x.ndim > 0)
    fn = jax.jit(full, donate_argnums=(0,))
    box = [(state0, jax.random.PRNGKey(0))]

    def step(i):
        box[0], metrics = fn(box[0], data[i % len(data)])
        jax.block_until_ready(metrics)

    return Meter(step)


def side_by_side(algo: str, members: int, variants: list[str], seconds: float, rounds: int,
                 compile: bool = False) -> tuple[dict[str, float], dict[str, float]]:
    """Median updates/s (wall, and per CPU-second) of offshift and the JAX reference, timed in
    alternating rounds so that a drift of the host's speed falls on both alike."""
    meters = {"offshift": offshift_meter(algo, members)}
    if compile:  # the whole update as one graph
        meters["offshift compiled"] = offshift_meter(algo, members, compile=True)
    for v in variants if algo == "cql" else ["-"]:
        meters[f"jax {v}" if algo == "cql" else "jax"] = jax_meter(algo, members, v if algo == "cql" else "c1")
    res: dict[str, list[tuple[float, float]]] = {k: [] for k in meters}
    loads = []
    for _ in range(rounds):
        for k, m in meters.items():
            res[k].append(m.measure(seconds))
        loads.append(os.getloadavg()[0])
    med = {k: statistics.median(r for r, _ in v) for k, v in res.items()}
    # per CPU-second: what the update costs when the process has the core (on a busy machine
    # the wall rate mostly measures how often it was descheduled)
    per_cpu = {k: statistics.median(r / c for r, c in v) for k, v in res.items()}
    for k, v in res.items():
        rs = [r for r, _ in v]
        cpu = statistics.median(c for _, c in v)
        print(f"  {algo} small M={members:<2} {k:<17} {med[k]:8.1f} upd/s (rounds {min(rs):.1f}-{max(rs):.1f}; "
              f"cpu/wall {cpu:.2f}) x{med[k] / med['offshift']:.2f} | {per_cpu[k]:8.1f} upd/cpu-s "
              f"x{per_cpu[k] / per_cpu['offshift']:.2f} vs offshift  [{load()}]", flush=True)
    print(f"  (load 1-min over the rounds: {min(loads):.2f}-{max(loads):.2f})")
    return med, per_cpu


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--check-only", action="store_true")
    p.add_argument("--skip-check", action="store_true")
    p.add_argument("--members", default="1,6", help="comma-separated member counts to time")
    p.add_argument("--algos", default="bcq,cql")
    p.add_argument("--cql-variants", default="c1,c8,c32,s-c1,s-c8,s-c32,t-c32,s-t-c32,u-c8")
    p.add_argument("--seconds", type=float, default=2.0, help="per measurement")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (median reported)")
    p.add_argument("--tcmalloc", action="store_true", help=f"re-exec with LD_PRELOAD={TCMALLOC}")
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU (read at import)")
    p.add_argument("--compile", action="store_true", help="also time offshift's compile=True update in the same rounds")
    args = p.parse_args(argv)

    if args.tcmalloc:
        BO.reexec_with_tcmalloc(__file__, argv)

    import torch

    torch.set_num_threads(1)
    print(f"jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__} (1 thread), "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}, LD_PRELOAD={os.environ.get('LD_PRELOAD', '')!r}, "
          f"cpus {os.cpu_count()}, " + (f"pinned to cpu {PINNED}" if PINNED is not None else "not pinned")
          + f", {load()}", flush=True)
    algos = args.algos.split(",")
    variants = args.cql_variants.split(",")

    if not args.skip_check:
        print("\nequality check: max |offshift - JAX| over every parameter/target/multiplier after updates 1, 2, 3")
        for algo in algos:
            cases = [("c1", False)]
            if algo == "cql":
                cases += [(v, False) for v in variants if v != "c1"] + [("c1", True)]
            for variant, bc in cases:
                for dt in ("float64", "float32"):
                    for m in (1, 3):
                        diffs, scale = check(algo, m, dt, variant=variant, bc=bc)
                        tag = f"{algo}{' ' + variant if algo == 'cql' else ''}{' BC' if bc else ''}"
                        print(f"  {tag:<14} M={m} {dt}: " + ", ".join(f"{d:.2e}" for d in diffs)
                              + f"   (max |param| {scale:.2f})", flush=True)
    if args.check_only:
        return

    print(f"\nupdates/s, one thread, median of {args.rounds} alternating rounds of >= {args.seconds:g} s")
    for algo in algos:
        for m in (int(x) for x in args.members.split(",")):
            side_by_side(algo, m, variants, args.seconds, args.rounds, compile=args.compile)


if __name__ == "__main__":
    sys.exit(main())
