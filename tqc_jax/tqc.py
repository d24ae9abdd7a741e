"""TQC: SAC with N quantile critics whose pooled target atoms are truncated (Kuznetsov et al., 2020).

`make_tqc(cfg, obs_size, action_size)` returns the pure core: `init`, `update_fn`, `act`.
The number of atoms dropped is `state.hparams.n_dropped_per_critic`, a traced leaf, so sweeps
over it and ACC share one compiled program.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tqc_jax import losses
from tqc_jax.agent import Agent, HParams, Transition, check_sizes, default_hparams, make_agent
from tqc_jax.config import TQCConfig
from tqc_jax.networks import Actor, CriticEnsemble, apply_critic, critic_loss_keys, sample_tanh_gaussian


def make_tqc(cfg: TQCConfig, obs_size: int, action_size: int) -> Agent:
    if not isinstance(cfg, TQCConfig):
        raise TypeError(f"make_tqc needs a TQCConfig, got {type(cfg).__name__}")
    obs_size, action_size = check_sizes(obs_size, action_size)
    n_critics, n_quantiles = cfg.n_critics, cfg.n_quantiles
    actor = Actor(action_size, cfg.actor_hidden, cfg.compute_dtype, cfg.d2rl)
    critic = CriticEnsemble(n_critics, n_quantiles, cfg.critic_hidden, cfg.critic_layer_norm, cfg.compute_dtype,
                            cfg.critic_dropout, cfg.d2rl)

    def critic_loss(critic_params, target_critic_params, actor_params, alpha, hp: HParams, batch: Transition, key):
        """Quantile Huber loss of every critic against the truncated pooled target atoms."""
        key, target_dropout, dropout = critic_loss_keys(critic, key)
        mean, log_std = actor.apply(actor_params, batch.next_obs)
        next_action, next_log_prob = sample_tanh_gaussian(mean, log_std, key)
        next_atoms = apply_critic(critic, target_critic_params, batch.next_obs, next_action, target_dropout)  # (B, N, M)
        truncation = losses.truncate_pooled_atoms(next_atoms, hp.n_dropped_per_critic)  # atoms (B, N·M)
        targets = jax.lax.stop_gradient(
            losses.soft_td_target(batch.reward, batch.discount, hp.gamma, truncation.atoms, alpha, next_log_prob)
        )  # (B, N·M), only the first kN of each row count
        atoms = apply_critic(critic, critic_params, batch.obs, batch.action, dropout)  # (B, N, M)
        loss = losses.quantile_huber_loss(atoms, targets, cfg.huber_kappa, truncation.mask)
        metrics = {
            "mean_q": jnp.mean(atoms),
            "mean_target": losses.masked_mean(targets, truncation.mask),
            "dropped_per_critic": losses.dropped_atoms_per_critic(truncation, n_critics, n_quantiles),
            "n_kept_atoms": losses.n_kept_atoms(n_critics, n_quantiles, hp.n_dropped_per_critic),
        }
        return loss, metrics

    def actor_value(atoms: jax.Array, hp: HParams) -> jax.Array:
        """Mean of all N·M atoms (the paper), or of the kept ones with `truncate_actor`."""
        if not cfg.truncate_actor:
            return jnp.mean(atoms, axis=(1, 2))
        truncation = losses.truncate_pooled_atoms(atoms, hp.n_dropped_per_critic)
        if truncation.mask is None:  # a Python int drop count (static): exactly the kept atoms came back
            return jnp.mean(truncation.atoms, axis=-1)
        weights = truncation.mask.astype(atoms.dtype)  # (N·M,)
        return jnp.sum(truncation.atoms * weights, axis=-1) / jnp.maximum(jnp.sum(weights), 1.0)

    hparams = default_hparams(cfg, action_size, n_dropped_per_critic=float(cfg.n_dropped_per_critic))
    return make_agent(cfg, obs_size, action_size, critic, critic_loss, actor_value, actor, hparams)
