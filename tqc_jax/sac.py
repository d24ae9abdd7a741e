"""SAC with clipped double-Q (Haarnoja et al., 2018): the baseline, with TQC's contract and actor."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tqc_jax import losses
from tqc_jax.agent import Agent, AgentState, HParams, Transition, check_sizes, default_hparams, make_agent
from tqc_jax.config import SACConfig
from tqc_jax.networks import Actor, CriticEnsemble, apply_critic, critic_loss_keys, sample_tanh_gaussian

SACState = AgentState


def make_sac(cfg: SACConfig, obs_size: int, action_size: int) -> Agent:
    if not isinstance(cfg, SACConfig):
        raise TypeError(f"make_sac needs a SACConfig, got {type(cfg).__name__}")
    obs_size, action_size = check_sizes(obs_size, action_size)
    actor = Actor(action_size, cfg.actor_hidden, cfg.compute_dtype, cfg.d2rl)
    critic = CriticEnsemble(cfg.n_critics, 1, cfg.critic_hidden, cfg.critic_layer_norm, cfg.compute_dtype,
                            cfg.critic_dropout, cfg.d2rl)

    def critic_loss(critic_params, target_critic_params, actor_params, alpha, hp: HParams, batch: Transition, key):
        """Σ_n ½ E[(Q_n(s, a) − y)²], y = r + γ·discount·(min_n Q̄_n(s', a') − α log π(a'|s'))."""
        key, target_dropout, dropout = critic_loss_keys(critic, key)
        mean, log_std = actor.apply(actor_params, batch.next_obs)
        next_action, next_log_prob = sample_tanh_gaussian(mean, log_std, key)
        next_q = jnp.min(apply_critic(critic, target_critic_params, batch.next_obs, next_action, target_dropout), axis=1)
        targets = jax.lax.stop_gradient(
            losses.soft_td_target(batch.reward, batch.discount, hp.gamma, next_q, alpha, next_log_prob)
        )[:, 0]  # (B,)
        q_values = apply_critic(critic, critic_params, batch.obs, batch.action, dropout)[..., 0]  # (B, N)
        loss = losses.mse_critic_loss(q_values, targets)
        return loss, {"mean_q": jnp.mean(q_values), "mean_target": jnp.mean(targets)}

    def actor_value(q_values: jax.Array, hp: HParams) -> jax.Array:
        """min_n Q_n(s, a): the clipped double-Q estimate."""
        return jnp.min(q_values[..., 0], axis=1)

    hparams = default_hparams(cfg, action_size)
    return make_agent(cfg, obs_size, action_size, critic, critic_loss, actor_value, actor, hparams)
