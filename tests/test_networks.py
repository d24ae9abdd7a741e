"""Actor and critic ensemble: shapes, stacked independent critics, the tanh log-density, the init."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from tqc_jax.networks import Actor, Critic, CriticEnsemble, sample_tanh_gaussian


def test_ensemble_is_one_stacked_module(key):
    ens = CriticEnsemble(n_critics=4, n_outputs=7, hidden=(16, 8))
    obs, act = jnp.ones((3, 5)), jnp.zeros((3, 2))
    params = ens.init(key, obs, act)
    for leaf in jax.tree.leaves(params):
        assert leaf.shape[0] == 4  # every parameter carries the critic axis
    out = ens.apply(params, obs, act)
    assert out.shape == (3, 4, 7)  # (batch, n_critics, n_quantiles)
    # each slice of the stacked params is one ordinary critic, and they are initialised independently
    single = Critic(n_outputs=7, hidden=(16, 8))
    for n in range(4):
        member = {"params": jax.tree.map(lambda x: x[n], params["params"]["critics"])}
        np.testing.assert_allclose(single.apply(member, obs, act), out[:, n], rtol=1e-6)
    kernels = params["params"]["critics"]["MLP_0"]["Dense_0"]["kernel"]
    assert not np.allclose(kernels[0], kernels[1])


def test_torch_default_init_bounds(key):
    params = CriticEnsemble(2, 3, (64,)).init(key, jnp.ones((1, 10)), jnp.ones((1, 2)))["params"]["critics"]
    for layer, fan_in in (("Dense_0", 12), ("Dense_1", 64)):
        for name in ("kernel", "bias"):
            w = np.asarray(params["MLP_0"][layer][name])
            bound = 1 / math.sqrt(fan_in)
            assert np.abs(w).max() <= bound
            if w.size > 100:  # uniform on ±bound has std bound/√3
                np.testing.assert_allclose(w.std(), bound / math.sqrt(3), rtol=0.15)


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    rng = np.random.default_rng(1)
    mean = rng.normal(size=(200, 3)).astype(np.float32) * 2
    log_std = rng.uniform(-2, 1, size=(200, 3)).astype(np.float32)
    key = jax.random.key(3)
    action, log_prob = sample_tanh_gaussian(jnp.asarray(mean), jnp.asarray(log_std), key)
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    u = mean + np.exp(log_std) * eps
    gauss = -0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    expected = np.sum(gauss - np.log(1 - np.tanh(u) ** 2), axis=1)
    np.testing.assert_allclose(np.asarray(action), np.tanh(u), rtol=1e-5, atol=1e-6)
    ok = np.abs(u).max(axis=1) < 5  # the naive float64 formula loses precision as tanh saturates
    np.testing.assert_allclose(np.asarray(log_prob)[ok], expected[ok], rtol=1e-4, atol=1e-4)
    assert np.isfinite(np.asarray(log_prob)).all()


def test_actor_log_std_is_clipped(key):
    actor = Actor(action_size=2, hidden=(8,))
    params = actor.init(key, jnp.ones((1, 3)))
    params = jax.tree.map(lambda x: x * 1e4, params)  # drive the head far out
    mean, log_std = actor.apply(params, jax.random.normal(key, (50, 3)))
    assert float(log_std.min()) >= -20.0 and float(log_std.max()) <= 2.0


def test_bfloat16_compute_is_close_to_float32(key):
    obs, act = jax.random.normal(key, (32, 5)), jnp.zeros((32, 2))
    f32 = CriticEnsemble(2, 4, (64, 64))
    bf16 = CriticEnsemble(2, 4, (64, 64), compute_dtype="bfloat16")
    params = f32.init(key, obs, act)
    a, b = f32.apply(params, obs, act), bf16.apply(params, obs, act)
    assert b.dtype == jnp.float32 and jax.tree.leaves(params)[0].dtype == jnp.float32
    assert float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a)) < 2e-2
