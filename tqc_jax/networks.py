"""Networks: a tanh-squashed Gaussian actor and a critic ensemble held as ONE stacked module.

Layers use PyTorch's default initialisation (uniform in ±1/sqrt(fan_in) for weights and biases),
as the official TQC code does, and optionally bf16 matmul operands with fp32 accumulation.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0


def _torch_uniform(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Dense(nn.Module):
    """y = x W + b with fp32 params; `compute_dtype` sets the matmul operands, accumulation is fp32."""

    features: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        kernel = self.param("kernel", _torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        dtype = jnp.dtype(self.compute_dtype)
        y = jax.lax.dot_general(
            x.astype(dtype),
            kernel.astype(dtype),
            (((x.ndim - 1,), (0,)), ((), ())),
            preferred_element_type=jnp.float32,
        )
        return y + bias


class MLP(nn.Module):
    """ReLU MLP; optional dropout and LayerNorm before each activation, in DroQ's order
    (Dense → Dropout → LayerNorm → ReLU; Hiraoka et al., 2022). Dropout has no parameters, so the
    parameter tree does not depend on its rate; it is active only where `deterministic` is False.

    `dense_inputs` (D2RL; Sinha et al., 2020): every hidden layer after the first takes the network's input
    concatenated after the previous layer's output, [h, x], so its kernel has width + input rows; the output
    layer takes the last hidden layer alone, as D2RL's networks do. Same parameter names, wider kernels."""

    hidden: Sequence[int]
    out: int
    layer_norm: bool = False
    compute_dtype: str = "float32"
    dropout_rate: float = 0.0
    deterministic: bool = True
    dense_inputs: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        inputs = x
        for i, width in enumerate(self.hidden):
            if self.dense_inputs and i > 0:
                x = jnp.concatenate([x, inputs], axis=-1)
            x = Dense(width, self.compute_dtype)(x)
            if self.dropout_rate > 0.0:
                x = nn.Dropout(self.dropout_rate, deterministic=self.deterministic)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return Dense(self.out, self.compute_dtype)(x)


class Actor(nn.Module):
    """Gaussian policy head: returns (mean, log_std) of the pre-tanh action, log_std clipped to [-20, 2];
    `dense_inputs`: D2RL's dense connections of the observation (`MLP`)."""

    action_size: int
    hidden: Sequence[int]
    compute_dtype: str = "float32"
    dense_inputs: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_size, compute_dtype=self.compute_dtype,
                  dense_inputs=self.dense_inputs)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def sample_tanh_gaussian(mean: jax.Array, log_std: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised a = tanh(mean + std·ε) and log π(a) with the exact tanh change of variables."""
    std = jnp.exp(log_std)
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    pre_tanh = mean + std * eps
    gauss_log_prob = -0.5 * eps**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u| (no 1e-6 fudge)
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    log_prob = jnp.sum(gauss_log_prob - log_det, axis=-1)
    return jnp.tanh(pre_tanh), log_prob


class Critic(nn.Module):
    """One critic: (obs, action) -> `n_outputs` values (M quantile atoms for TQC, 1 Q-value for SAC);
    `dense_inputs`: D2RL's dense connections of [obs, action] (`MLP`)."""

    n_outputs: int
    hidden: Sequence[int]
    layer_norm: bool = False
    compute_dtype: str = "float32"
    dropout_rate: float = 0.0
    deterministic: bool = True
    dense_inputs: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden, self.n_outputs, self.layer_norm, self.compute_dtype, self.dropout_rate,
                   self.deterministic, self.dense_inputs, name="MLP_0")(x)


def apply_critic(critic: "CriticEnsemble", params, obs: jax.Array, action: jax.Array, key: jax.Array) -> jax.Array:
    """The critic as training calls it: with its dropout active, masks drawn from `key` (DroQ; the
    target critic too, as DroQ and SBX do); the plain deterministic call where it has no dropout."""
    if critic.dropout_rate > 0.0:
        return critic.apply(params, obs, action, deterministic=False, rngs={"dropout": key})
    return critic.apply(params, obs, action)


def critic_loss_keys(critic: "CriticEnsemble", key: jax.Array) -> tuple[jax.Array, jax.Array | None, jax.Array | None]:
    """A critic loss's key as (its own key, the target critic's dropout key, the critic's): split in three only
    where the critic has dropout, so without it the loss draws exactly what it drew before dropout existed."""
    if critic.dropout_rate > 0.0:
        key, target_key, online_key = jax.random.split(key, 3)
        return key, target_key, online_key
    return key, None, None


class CriticEnsemble(nn.Module):
    """N independent critics in one module: params carry a leading axis N; output (batch, N, n_outputs).

    With `dropout_rate` > 0 (DroQ) a call with `deterministic=False` needs a "dropout" PRNG key
    (`rngs={"dropout": key}`); every critic, row and unit draws its own mask. The default call is
    deterministic, the networks without dropout."""

    n_critics: int
    n_outputs: int
    hidden: Sequence[int]
    layer_norm: bool = False
    compute_dtype: str = "float32"
    dropout_rate: float = 0.0
    dense_inputs: bool = False  # D2RL (`MLP`)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, deterministic: bool = True) -> jax.Array:
        stacked = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True, "dropout": True},
            in_axes=None,
            out_axes=-2,  # (..., N, n_outputs)
            axis_size=self.n_critics,
        )
        return stacked(self.n_outputs, self.hidden, self.layer_norm, self.compute_dtype, self.dropout_rate,
                       deterministic, self.dense_inputs, name="critics")(obs, action)
