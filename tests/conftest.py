"""Shared helpers: tiny configurations and random batches, so the suite runs fast on 2 CPU cores."""

import functools
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports MuJoCo: the render test makes a video

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tqc_jax import SACConfig, TQCConfig, Transition, make_sac, make_tqc

OBS, ACT = 6, 2


def tiny_tqc(**overrides) -> TQCConfig:
    kw = dict(n_critics=3, n_quantiles=5, n_dropped_per_critic=1, critic_hidden=(32, 32), actor_hidden=(32, 32))
    kw.update(overrides)
    return TQCConfig(**kw)


def tiny_sac(**overrides) -> SACConfig:
    kw = dict(critic_hidden=(32, 32), actor_hidden=(32, 32))
    kw.update(overrides)
    return SACConfig(**kw)


def random_batch(key, batch_size: int = 16, obs_size: int = OBS, action_size: int = ACT, lead=()) -> Transition:
    k = jax.random.split(key, 5)
    shape = tuple(lead) + (batch_size,)
    return Transition(
        obs=jax.random.normal(k[0], shape + (obs_size,)),
        action=jax.random.uniform(k[1], shape + (action_size,), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(k[2], shape),
        discount=(jax.random.uniform(k[3], shape) > 0.2).astype(jnp.float32),
        next_obs=jax.random.normal(k[4], shape + (obs_size,)),
    )


def _numeric_leaves(tree):
    """Leaves as NumPy arrays; typed PRNG keys become their raw key data."""
    out = []
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out.append(np.asarray(leaf))
    return out


def tree_allclose(a, b, **kw) -> bool:
    la, lb = _numeric_leaves(a), _numeric_leaves(b)
    return len(la) == len(lb) and all(np.allclose(x, y, **kw) for x, y in zip(la, lb))


def tree_equal(a, b) -> bool:
    la, lb = _numeric_leaves(a), _numeric_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def pytest_xdist_auto_num_workers(config):
    """`-n auto` (pyproject.toml's addopts): one worker per core, at most 4. Each worker is a process with its own
    JAX runtime and compiled programs (about 1 GB each); beyond 4 the suite's few long end-to-end tests set its time."""
    return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


@pytest.fixture
def key():
    return jax.random.key(0)


@functools.lru_cache(maxsize=None)
def agent_for(cfg):
    """One agent (and so one set of compiled programs) per config across the whole suite."""
    make = make_tqc if isinstance(cfg, TQCConfig) else make_sac
    return make(cfg, OBS, ACT)


@functools.lru_cache(maxsize=None)
def jit_update(cfg):
    return jax.jit(agent_for(cfg).update_fn)
