"""Pendulum swing-up in pure JAX: gymnasium's Pendulum-v1 dynamics, for fast tests and examples.

θ̈ = 3g/(2l)·sin θ + 3/(ml²)·u, semi-implicit Euler with dt = 0.05, |θ̇| ≤ 8, |u| ≤ 2;
reward −(θ² + 0.1 θ̇² + 0.001 u²) with θ normalised to [−π, π); obs (cos θ, sin θ, θ̇); never terminates.
Actions in [−1, 1] are scaled to the torque range.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.core import EnvState

MAX_SPEED, MAX_TORQUE, DT, G, M, L = 8.0, 2.0, 0.05, 10.0, 1.0, 1.0


class Pendulum:
    observation_size = 3
    action_size = 1

    def reset(self, rng: jax.Array) -> EnvState:
        theta_key, speed_key = jax.random.split(rng)
        theta = jax.random.uniform(theta_key, (), minval=-jnp.pi, maxval=jnp.pi)
        speed = jax.random.uniform(speed_key, (), minval=-1.0, maxval=1.0)
        q = jnp.stack([theta, speed])
        return EnvState(q, self._obs(q), jnp.zeros(()), jnp.zeros(()))

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        theta, speed = state.pipeline_state
        torque = MAX_TORQUE * jnp.clip(action[0], -1.0, 1.0)
        angle = (theta + jnp.pi) % (2 * jnp.pi) - jnp.pi
        reward = -(angle**2 + 0.1 * speed**2 + 0.001 * torque**2)
        speed = jnp.clip(speed + (3 * G / (2 * L) * jnp.sin(theta) + 3.0 / (M * L**2) * torque) * DT, -MAX_SPEED, MAX_SPEED)
        q = jnp.stack([theta + speed * DT, speed])
        return state.replace(pipeline_state=q, obs=self._obs(q), reward=reward, done=jnp.zeros(()))

    @staticmethod
    def _obs(q: jax.Array) -> jax.Array:
        return jnp.stack([jnp.cos(q[0]), jnp.sin(q[0]), q[1]])
