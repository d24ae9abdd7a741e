"""The losses of TQC and SAC as small pure functions; each docstring names its equation (REFERENCE.md §1)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Numeric = int | float | jax.Array


def quantile_fractions(n_quantiles: int) -> jax.Array:
    """τ_m = (2m − 1) / (2M), m = 1..M: the midpoints the M atoms estimate."""
    return (2.0 * jnp.arange(1, n_quantiles + 1, dtype=jnp.float32) - 1.0) / (2.0 * n_quantiles)


def huber(u: jax.Array, kappa: Numeric) -> jax.Array:
    """H_κ(u) = ½u² if |u| ≤ κ else κ(|u| − ½κ)."""
    abs_u = jnp.abs(u)
    return jnp.where(abs_u <= kappa, 0.5 * u**2, kappa * (abs_u - 0.5 * kappa))


def quantile_huber_loss(
    quantiles: jax.Array, targets: jax.Array, kappa: Numeric = 1.0, target_mask: jax.Array | None = None
) -> jax.Array:
    """Mean over batch, critics, atoms and targets of ρ_τm(y_i − θ_n^m), ρ_τ(u) = |τ − 1{u<0}| H_κ(u).

    quantiles: (B, N, M) current atoms; targets: (B, K), held fixed by the caller;
    target_mask: optional (K,) or (B, K) weights of the targets that count (a traced truncation).
    """
    n_quantiles = quantiles.shape[-1]
    u = targets[:, None, None, :] - quantiles[..., None]  # (B, N, M, K)
    tau = quantile_fractions(n_quantiles)[None, None, :, None]  # (1, 1, M, 1)
    rho = jnp.abs(tau - (u < 0).astype(u.dtype)) * huber(u, kappa)  # (B, N, M, K)
    if target_mask is None:
        return jnp.mean(rho)
    weights = jnp.broadcast_to(target_mask, targets.shape).astype(rho.dtype)  # (B, K)
    per_target = jnp.mean(rho, axis=(1, 2))  # (B, K): mean over critics and atoms
    return jnp.sum(per_target * weights) / jnp.maximum(jnp.sum(weights), 1.0)


class Truncation(NamedTuple):
    """The kept target atoms, ascending, with the mask of the ones that count and their pooled indices."""

    atoms: jax.Array  # (B, K) ascending
    mask: jax.Array | None  # (K,) bool, None when the drop count was static
    indices: jax.Array  # (B, K) int: index into the pooled N·M atoms (critic = index // M)


def n_kept_atoms(n_critics: int, n_quantiles: int, n_dropped_per_critic: Numeric) -> Numeric:
    """kN = N·M − round(N·d): d may be fractional (ACC's β), the total dropped is rounded."""
    if isinstance(n_dropped_per_critic, int):
        return n_critics * (n_quantiles - n_dropped_per_critic)
    n_dropped = jnp.round(n_critics * jnp.asarray(n_dropped_per_critic, jnp.float32))
    return n_critics * n_quantiles - n_dropped.astype(jnp.int32)


def truncate_pooled_atoms(atoms: jax.Array, n_dropped_per_critic: Numeric) -> Truncation:
    """Pool the N·M atoms and keep the smallest kN: `top_k` on the negated atoms (TQC target set).

    atoms: (B, N, M). A Python int drop count is static (exactly kN atoms returned, no mask); any other
    value is traced: all N·M atoms come back sorted with a mask, so changing it needs no recompilation.
    """
    batch, n_critics, n_quantiles = atoms.shape
    pooled = atoms.reshape(batch, n_critics * n_quantiles)  # (B, N·M)
    if isinstance(n_dropped_per_critic, int):
        k = n_kept_atoms(n_critics, n_quantiles, n_dropped_per_critic)
        neg_kept, indices = jax.lax.top_k(-pooled, k)  # (B, kN): largest of −z = smallest of z
        return Truncation(-neg_kept, None, indices)
    neg_sorted, indices = jax.lax.top_k(-pooled, n_critics * n_quantiles)
    mask = jnp.arange(n_critics * n_quantiles) < n_kept_atoms(n_critics, n_quantiles, n_dropped_per_critic)
    return Truncation(-neg_sorted, mask, indices)


def dropped_atoms_per_critic(truncation: Truncation, n_critics: int, n_quantiles: int) -> jax.Array:
    """How many of each critic's M atoms the truncation dropped, averaged over the batch: (N,)."""
    critic_of = truncation.indices // n_quantiles  # (B, K)
    kept = jax.nn.one_hot(critic_of, n_critics, dtype=jnp.float32)  # (B, K, N)
    if truncation.mask is not None:
        kept = kept * truncation.mask[None, :, None].astype(jnp.float32)
    return n_quantiles - jnp.mean(jnp.sum(kept, axis=1), axis=0)


def soft_td_target(
    reward: jax.Array, discount: jax.Array, gamma: Numeric, next_values: jax.Array, alpha: Numeric,
    next_log_prob: jax.Array,
) -> jax.Array:
    """y = r + γ·discount·(z − α log π(a'|s')); discount is 0 at terminations, 1 at truncations (γ^(k−1) ×
    not-terminated for a k-step return, whose r is then the k rewards' discounted sum).

    reward, discount, next_log_prob: (B,); next_values: (B, K) atoms or (B, 1) a Q-value.
    """
    bootstrap = gamma * discount[:, None]  # (B, 1)
    return reward[:, None] + bootstrap * (next_values - alpha * next_log_prob[:, None])


def masked_mean(values: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Mean of (B, K) values over the entries a (K,) mask keeps (all when mask is None)."""
    if mask is None:
        return jnp.mean(values)
    weights = jnp.broadcast_to(mask, values.shape).astype(values.dtype)
    return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def actor_loss(alpha: Numeric, log_prob: jax.Array, q_value: jax.Array) -> jax.Array:
    """E_s[α log π(a|s) − Q(s, a)], a ~ π(·|s) reparameterised; log_prob, q_value: (B,)."""
    return jnp.mean(alpha * log_prob - q_value)


def temperature_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: Numeric) -> jax.Array:
    """E[−log α · (log π(a|s) + H_target)] with log π held fixed."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def mse_critic_loss(q_values: jax.Array, targets: jax.Array) -> jax.Array:
    """Σ_n ½ E[(Q_n(s, a) − y)²] over the critics (SAC; SB3's scaling). q_values: (B, N); targets: (B,)."""
    return 0.5 * jnp.sum(jnp.mean((q_values - targets[:, None]) ** 2, axis=0))


def polyak(target_params, online_params, tau: Numeric):
    """θ̄ ← (1 − τ) θ̄ + τ θ."""
    return jax.tree.map(lambda t, p: (1.0 - tau) * t + tau * p, target_params, online_params)
