"""BCQ, continuous (Fujimoto, Meger & Precup 2019), vectorized over a member axis.

Defaults are the authors' released code, sfujim/BCQ ``continuous_BCQ/BCQ.py`` and
``continuous_BCQ/main.py`` (cited per field below). One update, in the authors' order:

1. VAE:    ``L = ||D(s, z) - a||^2 + 0.5 * KL(N(mu, sigma) || N(0, 1))``, ``z = mu + sigma*eps``.
2. Critic: ``y = r + gamma*(1-d) * max_j [lmbda*min(Q1', Q2') + (1-lmbda)*max(Q1', Q2')](s', a_j)``
           with ``a_j = xi'(s', D(s', z_j))``, ``z_j ~ clip(N(0,1), -0.5, 0.5)``, j = 1..n (the VAE
           already updated in step 1); ``L = (Q1(s,a) - y)^2 + (Q2(s,a) - y)^2``.
3. Actor:  ``L = -Q1(s, xi(s, D(s, z)))`` with ``xi(s, a) = clip(a + phi*max*tanh(f(s, a)))``.
4. Polyak averaging of the critic and actor targets.

``act`` decodes ``num_eval_actions`` candidates per state, perturbs them and takes the
argmax of Q1 (the authors' ``select_action`` with 100 candidates).

Member axis: ``M`` agents, member m trains on ``Batch.rewards[:, m]``. Actor and twin critics
carry the member axis (critics as ``2M`` members). The VAE never sees a reward, and every
member's VAE would start from the same weights and see the same rows and the same noise,
so the M copies would compute bitwise the same thing: members share one VAE (members=1).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from offshift.algos import common as C
from offshift.algos.registry import Spaces
from offshift.buffer import Batch
from offshift.nets import VectorizedMLP, soft_update


@dataclass(frozen=True, kw_only=True)
class Config:
    """BCQ hyper-parameters (defaults: sfujim/BCQ, continuous_BCQ)."""

    actor_hidden: tuple[int, ...] = (400, 300)
    """Perturbation network hidden sizes (BCQ.py Actor: l1 400, l2 300)."""
    critic_hidden: tuple[int, ...] = (400, 300)
    """Each twin critic's hidden sizes (BCQ.py Critic: 400, 300)."""
    vae_hidden: tuple[int, ...] = (750, 750)
    """Encoder and decoder hidden sizes (BCQ.py VAE: e1/e2 and d1/d2 750)."""
    latent_dim: int | None = None
    """VAE latent size; None means 2 * action_dim (BCQ.py: latent_dim = action_dim * 2)."""
    actor_lr: float = 1e-3
    """Adam lr of the perturbation network (BCQ.py: actor_optimizer lr=1e-3)."""
    critic_lr: float = 1e-3
    """Adam lr of the critics (BCQ.py: critic_optimizer lr=1e-3)."""
    vae_lr: float = 1e-3
    """Adam lr of the VAE (BCQ.py: torch.optim.Adam(vae.parameters()), i.e. the default 1e-3)."""
    batch_size: int = 100
    """Minibatch size the Trainer samples (main.py --batch_size 100)."""
    gamma: float = 0.99
    """Discount (main.py --discount 0.99)."""
    tau: float = 0.005
    """Polyak rate of the targets (main.py --tau 0.005)."""
    lmbda: float = 0.75
    """Soft clipped double-Q weight on the min (main.py --lmbda 0.75)."""
    phi: float = 0.05
    """Maximum perturbation as a fraction of max_action (main.py --phi 0.05)."""
    num_sampled_actions: int = 10
    """VAE samples per next state in the target (BCQ.py train: repeat_interleave(next_state, 10))."""
    num_eval_actions: int = 100
    """Candidates per state in act() (BCQ.py select_action: repeat(100, 1))."""
    kl_weight: float = 0.5
    """Weight of the KL term in the VAE loss (BCQ.py: recon_loss + 0.5 * KL_loss)."""
    log_std_min: float = -4.0
    """Encoder log-std clamp, lower (BCQ.py VAE.forward: clamp(-4, 15))."""
    log_std_max: float = 15.0
    """Encoder log-std clamp, upper."""
    latent_clip: float = 0.5
    """Decoder samples z ~ clip(N(0,1), -c, c) (BCQ.py VAE.decode: clamp(-0.5, 0.5))."""
    compile: bool = False
    """Run the whole update -- VAE, critics, actor, Adam steps and targets, gradients by
    ``torch.func.grad`` -- as one ``torch.compile`` graph (:meth:`BCQ.update_in_graph`). The same
    algorithm and state as eager, equal to float tolerance; the first update compiles (tens of
    seconds). Not in the authors' code: a speed option, off by default."""

    def __post_init__(self) -> None:
        for name in ("actor_hidden", "critic_hidden", "vae_hidden"):
            C.check_hidden(name, getattr(self, name))
        if self.latent_dim is not None:
            C.check_int("latent_dim", self.latent_dim, minimum=1)
        for name in ("actor_lr", "critic_lr", "vae_lr", "phi", "latent_clip"):
            C.check_positive(name, getattr(self, name))
        C.check_positive("kl_weight", self.kl_weight, allow_zero=True)
        C.check_int("batch_size", self.batch_size, minimum=1)
        C.check_int("num_sampled_actions", self.num_sampled_actions, minimum=1)
        C.check_int("num_eval_actions", self.num_eval_actions, minimum=1)
        C.check_unit("gamma", self.gamma)
        C.check_unit("tau", self.tau, closed=True)
        C.check_unit("lmbda", self.lmbda, closed=True)
        if not self.log_std_min < self.log_std_max:
            raise C.ConfigError(f"log_std_min must be < log_std_max, got {self.log_std_min}, {self.log_std_max}")
        if not isinstance(self.compile, bool):
            raise C.ConfigError(f"compile must be a bool, got {self.compile!r}")


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Small: the same algorithm with 2x64 actor/critics and a 2x128 VAE (about 1/20 of the
    # paper's FLOPs per update); every other hyper-parameter as in the paper. Meant for
    # runs of 10^4-10^5 updates that take minutes on two cores.
    "small": {"actor_hidden": (64, 64), "critic_hidden": (64, 64), "vae_hidden": (128, 128)},
}


# -- pure loss helpers --------------------------------------------------------------------
def vae_terms(
    encoder: VectorizedMLP, decoder: VectorizedMLP, obs: torch.Tensor, actions: torch.Tensor, eps: torch.Tensor,
    *, max_action: float, log_std_min: float, log_std_max: float, kl_weight: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(loss, recon_loss, kl_loss)`` of the conditional VAE on ``obs [B,O], actions [B,A]``, ``eps [B,L]``."""
    mean, log_std = C.mlp_forward(encoder, torch.cat([obs, actions], -1)[None]).chunk(2, dim=-1)  # [1, B, L] each
    log_std = log_std.clamp(log_std_min, log_std_max)
    std = log_std.exp()
    z = mean + std * eps
    recon = decode(decoder, obs[None], z, max_action)  # [1, B, A]
    recon_loss = (recon[0] - actions).pow(2).mean()
    # BCQ.py: -0.5 * (1 + log(std^2) - mean^2 - std^2).mean()
    kl_loss = -0.5 * (1 + 2 * log_std - mean.pow(2) - std.pow(2)).mean()
    return recon_loss + kl_weight * kl_loss, recon_loss, kl_loss


def decode(
    decoder: VectorizedMLP, obs: torch.Tensor, z: torch.Tensor, max_action: float, repeat: int = 1
) -> torch.Tensor:
    """``D(s, z) = max * tanh(f(s, z))``; ``obs [1, R, O]``, ``z [1, R, L]`` -> ``[1, R, A]``.
    ``repeat > 1``: ``obs [1, R/repeat, O]``, each state once for its ``repeat`` latents
    (:func:`C.mlp_forward_repeated`)."""
    if repeat > 1:
        return max_action * torch.tanh(C.mlp_forward_repeated(decoder, obs, z, repeat))
    return max_action * torch.tanh(C.mlp_forward(decoder, torch.cat([obs, z], -1)))


def perturb(
    actor: VectorizedMLP, obs: torch.Tensor, actions: torch.Tensor, *, phi: float, max_action: float,
    repeat: int = 1, **kw: Any
) -> torch.Tensor:
    """``xi(s, a) = clip(a + phi*max*tanh(f(s, a)), -max, max)``; ``obs [1|M, R, O]``, ``actions [1|M, R, A]``
    (``repeat > 1``: ``obs [1|M, R/repeat, O]``, as in :func:`decode`)."""
    m = actor.members
    a = actions.expand(m, -1, -1)
    if repeat > 1:
        assert not kw, "perturb(repeat > 1) takes the actor's own parameters, all members"
        out = C.mlp_forward_repeated(actor, obs, a, repeat)
    else:
        out = C.mlp_forward(actor, torch.cat([obs.expand(m, -1, -1), a], -1), **kw)
    return (a + phi * max_action * torch.tanh(out)).clamp(-max_action, max_action)  # [M, R, A]


def bcq_target(
    decoder: VectorizedMLP, actor_target: VectorizedMLP, critic_target: VectorizedMLP,
    rewards: torch.Tensor, next_obs: torch.Tensor, not_done: torch.Tensor, z: torch.Tensor,
    *, gamma: float, lmbda: float, phi: float, max_action: float,
) -> torch.Tensor:
    """TD target ``[M, B]`` from ``rewards [M,B]``, ``next_obs [B,O]``, ``not_done [B]``, ``z [B, n, L]``."""
    b, n, _ = z.shape
    s = next_obs[None]  # [1, B, O]: each next state once for its n candidates
    sampled = decode(decoder, s, z.reshape(1, b * n, -1), max_action, repeat=n)  # [1, B*n, A]
    a = perturb(actor_target, s, sampled, phi=phi, max_action=max_action, repeat=n)  # [M, B*n, A]
    q = C.twin_q(critic_target, s, a, repeat=n)  # [2, M, B*n]
    q = lmbda * q.min(0).values + (1.0 - lmbda) * q.max(0).values  # [M, B*n] soft clipped double Q
    q = q.view(-1, b, n).max(-1).values  # [M, B]: best of the n candidates
    return rewards + not_done * gamma * q


def critic_terms(
    critic: VectorizedMLP, obs: torch.Tensor, actions: torch.Tensor, target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-member ``mse(Q1, y) + mse(Q2, y)`` ``[M]`` and Q1 on the data ``[M, B]``."""
    m = target.shape[0]
    q = C.twin_q(critic, obs[None], actions.expand(m, -1, -1))  # [2, M, B]
    loss = (q - target[None]).pow(2).mean(-1).sum(0)  # [M]
    return loss, q[0]


def actor_terms(
    decoder: VectorizedMLP, actor: VectorizedMLP, critic: VectorizedMLP, obs: torch.Tensor, z: torch.Tensor,
    *, phi: float, max_action: float,
) -> torch.Tensor:
    """Per-member ``-mean Q1(s, xi(s, D(s, z)))`` ``[M]``; gradients reach the actor only."""
    with torch.no_grad():
        sampled = decode(decoder, obs[None], z[None], max_action)  # [1, B, A]
    a = perturb(actor, obs[None], sampled, phi=phi, max_action=max_action)  # [M, B, A]
    m = a.shape[0]
    x = torch.cat([obs.expand(m, -1, -1), a], -1)
    q1 = C.mlp_forward(critic, x, detach_params=True, members=slice(0, m))  # [M, B, 1]
    return -q1.mean(dim=(1, 2))


# -- the agent ----------------------------------------------------------------------------
class BCQ:
    """M independent BCQ agents in one vectorized model (see the module docstring)."""

    def __init__(
        self, config: Config, spaces: Spaces, *, members: int, seed: int, device: torch.device,
        init_offsets: torch.Tensor | None, dtype: torch.dtype,
    ) -> None:
        cfg = self.config = config
        self.members = self.num_policies = members
        self.device, self.dtype = device, dtype
        self.obs_dim, self.act_dim = spaces.obs_dim, spaces.action_dim
        self.max_action = spaces.max_action
        self.latent_dim = cfg.latent_dim or 2 * self.act_dim
        o, a, lat = self.obs_dim, self.act_dim, self.latent_dim

        self.encoder = C.make_mlp(o + a, cfg.vae_hidden, 2 * lat, 1, seed=seed, stream=C.STREAM_VAE)
        self.decoder = C.make_mlp(o + lat, cfg.vae_hidden, a, 1, seed=seed, stream=C.STREAM_VAE + 50)
        self.actor = C.make_mlp(o + a, cfg.actor_hidden, a, members, seed=seed, stream=C.STREAM_ACTOR)
        self.critic = C.make_twin_critic(o + a, cfg.critic_hidden, members, seed=seed)
        for net in (self.encoder, self.decoder, self.actor, self.critic):
            net.to(device=device, dtype=dtype)
        C.add_init_offsets(self.critic, init_offsets)  # in the agent's dtype: no float32 rounding of -b/(1-gamma)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)

        self.vae_optimizer = C.adam([*self.encoder.parameters(), *self.decoder.parameters()], cfg.vae_lr)
        self.critic_optimizer = C.adam(self.critic.parameters(), cfg.critic_lr)
        self.actor_optimizer = C.adam(self.actor.parameters(), cfg.actor_lr)

        self.generator = C.seeded_generator(seed, C.STREAM_UPDATE, device)
        self.act_generator = C.seeded_generator(seed, C.STREAM_ACT, device)
        self.num_updates = 0

        self._in_graph = C.compile_whole(self.update_in_graph) if cfg.compile else None

    # -- training -----------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.config
        cast = C.batch_cast(batch, self.dtype, self.device, self.members)
        b, g, lat, like = cast[0].shape[0], self.generator, self.latent_dim, cast[0]
        # All noise of this update, [B, ...], shared by every member (common random numbers).
        noise = (C.randn((b, lat), g, like), C.randn((b, cfg.num_sampled_actions, lat), g, like),
                 C.randn((b, lat), g, like))
        if self._in_graph is not None:
            adams = tuple(C.adam_tensors(o) for o in (self.vae_optimizer, self.critic_optimizer, self.actor_optimizer))
            metrics = self._in_graph(adams, *cast, *noise)
        else:
            metrics = self._metrics(*self._update_eager(*self._inputs(*cast, *noise)))
        self.num_updates += 1
        return metrics

    def _inputs(self, *cast_and_noise: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The steps' inputs from :func:`C.batch_cast`'s tensors and the raw noise ``(eps, z_target,
        z_actor)``: the batch laid out (:func:`C.batch_arrange`), both latent draws clipped."""
        *cast, eps, z_target, z_actor = cast_and_noise
        clip = self.config.latent_clip
        return (*C.batch_arrange(*cast), eps, z_target.clamp(-clip, clip), z_actor.clamp(-clip, clip))

    def _metrics(self, vae_loss: torch.Tensor, recon_loss: torch.Tensor, kl_loss: torch.Tensor,
                 critic_loss: torch.Tensor, q1_data: torch.Tensor, target: torch.Tensor,
                 actor_loss: torch.Tensor) -> dict[str, torch.Tensor]:
        m = self.members
        shared = lambda t: t.detach().expand(m)  # noqa: E731 -- one VAE for all members
        return {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q_mean": q1_data.detach().mean(-1),
            "target_mean": target.mean(-1),
            "vae_loss": shared(vae_loss),
            "recon_loss": shared(recon_loss),
            "kl_loss": shared(kl_loss),
        }

    def _vae_terms(self, obs: torch.Tensor, actions: torch.Tensor, eps: torch.Tensor,
                   vae: Sequence[torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Step 1's loss, at the VAE's own parameters or at ``vae`` (encoder's then decoder's)."""
        cfg, encoder, decoder = self.config, self.encoder, self.decoder
        if vae is not None:
            n = 2 * len(encoder.layers)
            encoder, decoder = encoder.at(vae[:n]), decoder.at(vae[n:])
        return vae_terms(encoder, decoder, obs, actions, eps, max_action=self.max_action,
                         log_std_min=cfg.log_std_min, log_std_max=cfg.log_std_max, kl_weight=cfg.kl_weight)

    @torch.no_grad()
    def _target(self, rewards: torch.Tensor, next_obs: torch.Tensor, not_done: torch.Tensor,
                z_target: torch.Tensor) -> torch.Tensor:
        """Step 2's TD target, from the VAE just updated (as in the authors' code)."""
        cfg = self.config
        return bcq_target(self.decoder, self.actor_target, self.critic_target, rewards, next_obs, not_done, z_target,
                          gamma=cfg.gamma, lmbda=cfg.lmbda, phi=cfg.phi, max_action=self.max_action)

    def _actor_terms(self, obs: torch.Tensor, z_actor: torch.Tensor,
                     actor: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """Step 3's loss through the critic just updated, at the actor's parameters or at ``actor``."""
        net = self.actor if actor is None else self.actor.at(actor)
        return actor_terms(
            self.decoder, net, self.critic, obs, z_actor, phi=self.config.phi, max_action=self.max_action
        )

    def _soft_update_targets(self) -> None:
        soft_update(self.critic_target, self.critic, self.config.tau)
        soft_update(self.actor_target, self.actor, self.config.tau)

    def _update_eager(
        self, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
        not_done: torch.Tensor, eps: torch.Tensor, z_target: torch.Tensor, z_actor: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        """Steps 1-4 with autograd and the torch optimizers."""
        vae_loss, recon_loss, kl_loss = self._vae_terms(obs, actions, eps)  # 1. VAE
        self.vae_optimizer.zero_grad(set_to_none=True)
        vae_loss.backward()
        self.vae_optimizer.step()

        target = self._target(rewards, next_obs, not_done, z_target)  # 2. critics
        critic_loss, q1_data = critic_terms(self.critic, obs, actions, target)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.sum().backward()  # members are independent: the sum's gradient is each member's own
        self.critic_optimizer.step()

        actor_loss = self._actor_terms(obs, z_actor)  # 3. perturbation actor
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.sum().backward()
        self.actor_optimizer.step()

        self._soft_update_targets()  # 4. targets
        return vae_loss, recon_loss, kl_loss, critic_loss, q1_data, target, actor_loss

    @torch.no_grad()
    def update_in_graph(self, adams: Sequence[C.AdamTensors], *cast_and_noise: torch.Tensor) -> dict[str, torch.Tensor]:
        """The whole update as one function of tensors, which ``compile=True`` compiles: from
        :func:`C.batch_cast`'s tensors and the raw noise to the metrics, through
        :meth:`_steps_in_graph`. Eager, it computes what :meth:`update`'s eager path computes
        (tests/test_reference_bcq.py); it is the path only ``compile=True`` takes."""
        return self._metrics(*self._steps_in_graph(adams, *self._inputs(*cast_and_noise)))

    def _steps_in_graph(
        self, adams: Sequence[C.AdamTensors], obs: torch.Tensor, actions: torch.Tensor,
        rewards: torch.Tensor, next_obs: torch.Tensor, not_done: torch.Tensor, eps: torch.Tensor,
        z_target: torch.Tensor, z_actor: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        """Steps 1-4: the losses of :meth:`_update_eager`, their gradients by ``torch.func.grad``
        with respect to the parameter tensors ``adams`` holds (VAE, critic, actor:
        :func:`C.adam_tensors`), each step by :func:`C.adam_step_`."""
        vae_adam, critic_adam, actor_adam = adams

        def vae_loss(ps: list[torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
            loss, recon, kl = self._vae_terms(obs, actions, eps, ps)
            return loss, (loss, recon, kl)

        def critic_loss(ps: list[torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
            loss, q1 = critic_terms(self.critic.at(ps), obs, actions, target)
            return loss.sum(), (loss, q1)

        def actor_loss(ps: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
            loss = self._actor_terms(obs, z_actor, ps)
            return loss.sum(), loss

        grads, (vae, recon, kl) = torch.func.grad(vae_loss, has_aux=True)(vae_adam.params)  # 1. VAE
        C.adam_step_(vae_adam, grads)
        target = self._target(rewards, next_obs, not_done, z_target)  # 2. critics
        grads, (critic, q1_data) = torch.func.grad(critic_loss, has_aux=True)(critic_adam.params)
        C.adam_step_(critic_adam, grads)
        grads, actor = torch.func.grad(actor_loss, has_aux=True)(actor_adam.params)  # 3. perturbation actor
        C.adam_step_(actor_adam, grads)
        self._soft_update_targets()  # 4. targets
        return vae, recon, kl, critic, q1_data, target, actor

    # -- acting -------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, observations: torch.Tensor, *, explore: bool = False) -> torch.Tensor:
        """``[M, B, *obs] -> [M, B, A]``: argmax of Q1 over ``num_eval_actions`` perturbed VAE samples.

        The candidates are drawn from a generator of their own (``act_generator``), so
        evaluating never changes the training noise. ``explore`` has no meaning offline and
        is ignored.
        """
        m, b = observations.shape[0], observations.shape[1]
        assert m == self.members, (observations.shape, self.members)
        n, cfg = self.config.num_eval_actions, self.config
        obs = observations.to(self.device, self.dtype).reshape(m, b, -1)
        z = C.randn((b, n, self.latent_dim), self.act_generator, obs).clamp(-cfg.latent_clip, cfg.latent_clip)
        rep = obs[:, :, None, :].expand(m, b, n, self.obs_dim)  # [M, B, n, O]
        sampled = decode(
            self.decoder, rep.reshape(1, m * b * n, -1), z.expand(m, b, n, -1).reshape(1, m * b * n, -1),
            self.max_action,
        ).view(m, b * n, -1)  # [M, B*n, A]
        rep = rep.reshape(m, b * n, -1)
        a = perturb(self.actor, rep, sampled, phi=cfg.phi, max_action=self.max_action)  # [M, B*n, A]
        q1 = C.mlp_forward(self.critic, torch.cat([rep, a], -1), members=slice(0, m)).view(m, b, n)
        best = q1.argmax(-1)  # [M, B]
        a = a.view(m, b, n, -1)
        return a.gather(2, best[:, :, None, None].expand(m, b, 1, a.shape[-1])).squeeze(2)

    @torch.no_grad()
    def q_values(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``[2, M, B]``: both critics of every member at ``obs [M|1, B, O]``, ``actions [M, B, A]``."""
        obs = observations.to(self.device, self.dtype)
        return C.twin_q(self.critic, obs.reshape(obs.shape[0], obs.shape[1], -1), actions.to(self.device, self.dtype))

    # -- checkpointing ------------------------------------------------------------------
    def _modules(self) -> dict[str, torch.nn.Module]:
        return {
            "encoder": self.encoder, "decoder": self.decoder, "actor": self.actor, "critic": self.critic,
            "actor_target": self.actor_target, "critic_target": self.critic_target,
        }

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"vae": self.vae_optimizer, "critic": self.critic_optimizer, "actor": self.actor_optimizer}

    def state_dict(self) -> dict[str, Any]:
        return C.agent_state(self, "bcq")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        C.load_agent_state(self, "bcq", state)


def make(
    config: Config, spaces: Spaces, *, members: int | None = None, seed: int = 0, device: str | torch.device = "cpu",
    init_offsets: torch.Tensor | None = None, dtype: torch.dtype | None = None,
) -> BCQ:
    """Build ``members`` (None: 1) BCQ agents; ``init_offsets [M]`` is added to every critic's output bias."""
    members = 1 if members is None else members
    C.check_make_args("bcq", spaces, members, init_offsets)
    return BCQ(config, spaces, members=members, seed=seed, device=torch.device(device),
               init_offsets=init_offsets, dtype=C.resolve_dtype(dtype))
