"""Embed the pure TQC update in your own JAX code: jit + lax.scan over updates + vmap over seeds.

A one-step task (reward −‖a − a*‖²) stands in for your data: four seeds learn, each in its own
replay buffer, inside ONE compiled program per iteration. Run: python examples/embed_update.py
"""

import argparse

import jax
import jax.numpy as jnp

from tqc_jax import TQCConfig, Transition, buffer, make_tqc

OBS, ACT = 4, 2
BEST_ACTION = jnp.array([0.5, -0.3])


def collect(key, n):
    """Your environment goes here: n transitions of a one-step task with uniformly random actions."""
    obs_key, act_key = jax.random.split(key)
    obs = jax.random.normal(obs_key, (n, OBS))
    action = jax.random.uniform(act_key, (n, ACT), minval=-1.0, maxval=1.0)
    reward = -jnp.sum((action - BEST_ACTION) ** 2, axis=-1)
    return Transition(obs, action, reward, discount=jnp.zeros(n), next_obs=obs)


def make(utd: int = 50, batch_size: int = 128, capacity: int = 10_000):
    """(the agent, a seed's init: key -> (agent state, buffer, key), the jitted iteration of all seeds at once)."""
    cfg = TQCConfig(
        n_critics=3, n_quantiles=10, n_dropped_per_critic=0, critic_hidden=(64, 64), actor_hidden=(64, 64),
        autotune_alpha=False, init_alpha=0.01, actor_lr=1e-3, critic_lr=1e-3,
    )
    tqc = make_tqc(cfg, OBS, ACT)
    example = jax.tree.map(lambda x: x[0], collect(jax.random.key(0), 1))

    def init(key):
        agent_key, buffer_key = jax.random.split(key)
        return tqc.init(agent_key), buffer.init(capacity, example), buffer_key

    def iteration(agent_state, buffer_state, key):
        """Collect 256 transitions, then `utd` gradient steps on one (utd, batch) sample."""
        key, collect_key, sample_key = jax.random.split(key, 3)
        buffer_state = buffer.add(buffer_state, collect(collect_key, 256))
        batches = buffer.sample(buffer_state, sample_key, (utd, batch_size))
        agent_state, metrics = jax.lax.scan(tqc.update_fn, agent_state, batches)
        return agent_state, buffer_state, key, jax.tree.map(lambda m: m[-1], metrics)

    # one compiled program trains every seed (jit outside the vmap); the agent states and the buffers are donated,
    # so they are updated in place (without donation every call would copy every seed's buffer)
    return tqc, init, jax.jit(jax.vmap(iteration), donate_argnums=(0, 1))


def main(seeds: int = 4, iterations: int = 30, utd: int = 50, batch_size: int = 128) -> jax.Array:
    tqc, init, step = make(utd, batch_size)
    seed_keys = jax.random.split(jax.random.key(42), seeds)
    agent_state, buffer_state, key = jax.vmap(init)(seed_keys)
    for i in range(iterations):
        agent_state, buffer_state, key, metrics = step(agent_state, buffer_state, key)
        if i % 5 == 4 or i == iterations - 1:
            print(f"iteration {i + 1}: critic loss per seed {jnp.round(metrics['critic_loss'], 4)}")

    probe = jnp.zeros((1, OBS))
    actions = jax.vmap(lambda p: tqc.act(p, probe, deterministic=True)[0])(agent_state.actor_params)
    error = jnp.linalg.norm(actions - BEST_ACTION, axis=-1)
    print(f"best action {BEST_ACTION}; learned, per seed:\n{jnp.round(actions, 3)}\n|error| {jnp.round(error, 3)}")
    return error


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--utd", type=int, default=50)
    args = parser.parse_args()
    main(args.seeds, args.iterations, args.utd)
