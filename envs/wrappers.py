"""Batched, auto-resetting wrappers on Brax's `Env` interface that keep what bootstrapping needs.

Brax's own `AutoResetWrapper` overwrites the last observation of an episode with the reset one
(and replays one cached initial state). Here the true last observation is kept in
`info['final_obs']`, time-limit truncation is `info['truncation']` (bootstrap), termination is
`done & ~truncation` (no bootstrap), and a reset either draws a fresh initial state (`reset="fresh"`)
or restarts from a random member of a pool of initial states drawn once (`reset="pool"`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from envs.core import count


def _where_done(done: jax.Array, if_done: Any, otherwise: Any) -> Any:
    """Per environment: leaves of `if_done` where done, else of `otherwise` (leading axis num_envs)."""

    def pick(x, y):
        mask = done.reshape(done.shape + (1,) * (jnp.ndim(x) - done.ndim)).astype(bool)
        return jnp.where(mask, x, y)

    return jax.tree.map(pick, if_done, otherwise)


def _observation_size(env: Any) -> Any:
    """Brax's `Env.observation_size` runs `reset` eagerly, op by op: about 5 s for ant on a CPU and
    seconds on a GPU, at every call. The shape of an abstract trace (`jax.eval_shape`) is the same
    number at the cost of one trace; other envs (and Brax's dict observations) answer themselves."""
    import sys

    brax_base = sys.modules.get("brax.envs.base")
    if brax_base is None or getattr(type(env), "observation_size", None) is not brax_base.PipelineEnv.observation_size:
        return env.observation_size
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    return obs.shape[-1] if isinstance(obs, jax.ShapeDtypeStruct) else env.observation_size


class Wrapper:
    def __init__(self, env: Any):
        self.env = env

    @property
    def observation_size(self) -> int:
        if isinstance(self.env, Wrapper):
            return self.env.observation_size
        if "_observation_size" not in self.__dict__:
            self._observation_size = _observation_size(self.env)
        return self._observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def unwrapped(self) -> Any:
        return getattr(self.env, "unwrapped", self.env)

    def __getattr__(self, name: str) -> Any:
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


class EpisodeWrapper(Wrapper):
    """Ends an episode after `episode_length` simulator steps, as Brax's wrapper counts them: one agent step is
    `action_repeat` simulator steps, so an episode lasts `agent_steps` = ceil(episode_length / action_repeat)
    agent steps; `info['steps']` counts simulator steps.

    With `action_repeat > 1` a termination in an early sub-step ends the agent step there: the later sub-steps
    leave the state as it was when it terminated and add no reward, so the final observation is the one at the
    termination and `done` is not lost when the env's own flag is not sticky (Brax's hopper: `1 - is_healthy`).
    Brax's wrapper reads `done` from the last sub-step only.
    """

    def __init__(self, env: Any, episode_length: int, action_repeat: int = 1):
        super().__init__(env)
        self.episode_length = count("episode_length", episode_length)
        self.action_repeat = count("action_repeat", action_repeat)
        self.agent_steps = -(-episode_length // action_repeat)

    def reset(self, rng: jax.Array):
        state = self.env.reset(rng)
        info = dict(state.info, steps=jnp.zeros(()), truncation=jnp.zeros(()))
        return state.replace(info=info)

    def step(self, state, action: jax.Array):
        def one(carry, _):
            current, ended = carry
            stepped = self.env.step(current, action)
            kept = jax.tree.map(lambda old, new: jnp.where(ended > 0, old, new), current, stepped)
            return (kept, jnp.maximum(ended, kept.done.astype(jnp.float32))), jnp.where(ended > 0, 0.0, stepped.reward)

        if self.action_repeat == 1:
            state = self.env.step(state, action)
            reward = state.reward
            terminated = state.done.astype(jnp.float32)
        else:  # as Brax, the rewards of the repeated sub-steps add up (here, up to a termination)
            (state, terminated), rewards = jax.lax.scan(one, (state, jnp.zeros(())), None, length=self.action_repeat)
            reward = jnp.sum(rewards, axis=0)
        steps = state.info["steps"] + self.action_repeat
        truncation = jnp.where(steps >= self.episode_length, 1.0 - terminated, 0.0)
        done = jnp.maximum(terminated, truncation)
        info = dict(state.info, steps=steps, truncation=truncation)
        return state.replace(reward=reward, done=done, info=info)


class VmapWrapper(Wrapper):
    """`num_envs` copies in lockstep: reset takes one key and splits it; step takes (num_envs, act)."""

    def __init__(self, env: Any, num_envs: int):
        super().__init__(env)
        self.num_envs = count("num_envs", num_envs)

    def reset(self, rng: jax.Array):
        return jax.vmap(self.env.reset)(jax.random.split(rng, self.num_envs))

    def reset_each(self, keys: jax.Array):
        """Reset every copy from its own key: keys (num_envs,)."""
        return jax.vmap(self.env.reset)(keys)

    def step(self, state, action: jax.Array):
        return jax.vmap(self.env.step)(state, action)


RESET_MODES = ("fresh", "pool")
_OWN_INFO = ("final_obs", "reset_key", "reset_pool")  # the info keys AutoResetWrapper adds on top of the env's


def _inner_info(info: dict) -> dict:
    """`info` without the keys AutoResetWrapper adds: what the wrapped env put there itself."""
    return {k: v for k, v in info.items() if k not in _OWN_INFO}


class AutoResetWrapper(Wrapper):
    """Resets finished environments, keeping the final obs for the transition.

    Wraps a `VmapWrapper`. After `step`, `obs` is what the policy sees next (a reset obs where the
    episode ended), `info['final_obs']` the true next obs of the transition just taken, and
    `reward`, `done`, `info['truncation']` describe that transition.

    `reset="fresh"`: every reset draws a new initial state, so the env's `reset` is part of every
    compiled step (for Brax's humanoid on the positional backend, about a third of the step's compile
    time on a CPU and about 9% of its run time at 4096 envs on a GPU). `reset="pool"`: `reset(rng)` draws
    `num_envs` initial states once and keeps them in `info['reset_pool']`; an env that ends restarts
    from a pool member picked uniformly at random (its own key), so the step holds no `reset`. Brax's
    own wrapper restarts each env from its one cached first state; the pool keeps the `num_envs`
    draws of the initial-state distribution in play for every env. Info keys the reset sets (the
    episode's step count, ...) are restored from the same member.
    """

    def __init__(self, env: Any, reset: str = "fresh"):
        super().__init__(env)
        if reset not in RESET_MODES:
            raise ValueError(f"env.reset={reset!r} is invalid: must be one of {RESET_MODES}")
        self.num_envs = env.num_envs
        self.reset_mode = reset

    def first_state(self, rng: jax.Array):
        """The envs' initial states, with this wrapper's info: `final_obs` and each env's `reset_key`."""
        rng, reset_rng = jax.random.split(rng)
        state = self.env.reset(reset_rng)
        return state.replace(info=dict(state.info, final_obs=state.obs,
                                       reset_key=jax.random.split(rng, self.num_envs)))

    def first_state_each(self, keys: jax.Array):
        """`first_state` with a key per env, (num_envs,): env i's initial state and `reset_key` come from `keys[i]`
        alone, so a group of envs drawn from their own keys starts as they do among any others (the sharded
        evaluation's shards start as those envs of one whole evaluation)."""
        keys = jax.vmap(jax.random.split)(keys)  # (num_envs, 2)
        state = self.env.reset_each(keys[:, 0])
        return state.replace(info=dict(state.info, final_obs=state.obs, reset_key=keys[:, 1]))

    def reset(self, rng: jax.Array):
        state = self.first_state(rng)
        if self.reset_mode == "pool":
            pool = dict(pipeline_state=state.pipeline_state, obs=state.obs, info=_inner_info(state.info))
            state = state.replace(info=dict(state.info, reset_pool=pool))
        return state

    def step(self, state, action: jax.Array):
        reset_key = state.info["reset_key"]
        pool = state.info["reset_pool"] if self.reset_mode == "pool" else None
        stepped = self.env.step(state.replace(info=_inner_info(state.info)), action)
        keys = jax.vmap(jax.random.split)(reset_key)  # (num_envs, 2)
        if pool is None:
            fresh = self.env.reset_each(keys[:, 0])
            fresh_pipeline, fresh_obs, fresh_info = fresh.pipeline_state, fresh.obs, fresh.info
        else:
            pick = jax.vmap(lambda k: jax.random.randint(k, (), 0, self.num_envs))(keys[:, 0])
            fresh_pipeline, fresh_obs, fresh_info = jax.tree.map(
                lambda x: x[pick], (pool["pipeline_state"], pool["obs"], pool["info"]))
        done = stepped.done
        shared = [k for k in stepped.info if k in fresh_info and k != "truncation"]
        info = dict(stepped.info)
        info.update(_where_done(done, {k: fresh_info[k] for k in shared}, {k: stepped.info[k] for k in shared}))
        info.update(final_obs=stepped.obs, reset_key=keys[:, 1])
        if pool is not None:
            info["reset_pool"] = pool
        return stepped.replace(
            pipeline_state=_where_done(done, fresh_pipeline, stepped.pipeline_state),
            obs=_where_done(done, fresh_obs, stepped.obs),
            info=info,
        )

    def without_autoreset(self) -> "NoAutoReset":
        """The same envs, reset like this wrapper's `reset` but never again: for evaluation, which
        counts each env's first episode only, so its compiled loop needs no `reset` (nor a pool)."""
        return NoAutoReset(self)


class NoAutoReset(Wrapper):
    """`AutoResetWrapper.without_autoreset()`: the same initial states (the same `reset` keys) and the
    same state layout; after an episode ends the env just goes on stepping (its `done` stays set only
    where the inner env says so), and `info['final_obs']` is the obs. Steps up to the first end of each
    env are those of the auto-reset wrapper."""

    def __init__(self, env: AutoResetWrapper):
        super().__init__(env)
        self.num_envs = env.num_envs

    def reset(self, rng: jax.Array):
        return self.env.first_state(rng)

    def reset_each(self, keys: jax.Array):
        """Each env from its own key, (num_envs,): `AutoResetWrapper.first_state_each`."""
        return self.env.first_state_each(keys)

    def step(self, state, action: jax.Array):
        stepped = self.env.env.step(state.replace(info=_inner_info(state.info)), action)
        return stepped.replace(info=dict(stepped.info, final_obs=stepped.obs, reset_key=state.info["reset_key"]))
