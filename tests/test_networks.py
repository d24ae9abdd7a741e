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


def _np_layer_norm(x, scale, bias, eps=1e-6):
    mean = x.mean(axis=-1, keepdims=True)
    var = ((x - mean) ** 2).mean(axis=-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * scale + bias


def test_critic_dropout_is_droq_order_and_matches_a_numpy_forward_pass(key):
    """Dense → Dropout → LayerNorm → ReLU: each dropped unit is 0, each kept one scaled by 1/(1−p), about a
    fraction p dropped; the output is the NumPy forward pass with those masks."""
    p, hidden = 0.25, (64, 32)
    critic = Critic(3, hidden, layer_norm=True, dropout_rate=p, deterministic=False)
    obs, act = jax.random.normal(key, (256, 5)), jax.random.uniform(jax.random.key(7), (256, 2), minval=-1)
    params = critic.init(key, obs, act)
    out, state = critic.apply(params, obs, act, rngs={"dropout": jax.random.key(1)}, capture_intermediates=True)
    w, seen = params["params"]["MLP_0"], state["intermediates"]["MLP_0"]
    x = np.concatenate([np.asarray(obs), np.asarray(act)], axis=1).astype(np.float64)
    dropped = []
    for i in range(len(hidden)):
        h = x @ np.asarray(w[f"Dense_{i}"]["kernel"]) + np.asarray(w[f"Dense_{i}"]["bias"])
        after = np.asarray(seen[f"Dropout_{i}"]["__call__"][0], np.float64)
        mask = after != 0.0
        np.testing.assert_allclose(after[mask], h[mask] / (1 - p), rtol=1e-5, atol=1e-6)
        dropped.append(1.0 - mask.mean())
        ln = w[f"LayerNorm_{i}"]
        x = np.maximum(_np_layer_norm(h * mask / (1 - p), np.asarray(ln["scale"]), np.asarray(ln["bias"])), 0.0)
    expected = x @ np.asarray(w[f"Dense_{len(hidden)}"]["kernel"]) + np.asarray(w[f"Dense_{len(hidden)}"]["bias"])
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-4, atol=1e-5)
    for frac, units in zip(dropped, (256 * 64, 256 * 32)):
        assert abs(frac - p) < 5 * math.sqrt(p * (1 - p) / units), (frac, p)


def test_ensemble_dropout_draws_a_mask_per_critic_and_is_off_by_default(key):
    obs, act = jax.random.normal(key, (16, 5)), jnp.zeros((16, 2))
    plain = CriticEnsemble(3, 4, (32, 32), layer_norm=True)
    droq = CriticEnsemble(3, 4, (32, 32), layer_norm=True, dropout_rate=0.1)
    params = plain.init(key, obs, act)
    # the parameter tree does not depend on the rate (a DroQ checkpoint is a plain one), and the default call
    # is the network without dropout
    assert jax.tree.structure(params) == jax.tree.structure(droq.init(key, obs, act))
    np.testing.assert_array_equal(np.asarray(droq.apply(params, obs, act)), np.asarray(plain.apply(params, obs, act)))
    # three identical critics: without dropout equal outputs; with it each critic draws its own masks
    same = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape), params)
    train = lambda k: np.asarray(droq.apply(same, obs, act, deterministic=False, rngs={"dropout": k}))  # noqa: E731
    np.testing.assert_allclose(np.asarray(plain.apply(same, obs, act))[:, 0], np.asarray(plain.apply(same, obs, act))[:, 2])
    a, b = train(jax.random.key(1)), train(jax.random.key(2))
    assert not np.allclose(a[:, 0], a[:, 1]) and not np.allclose(a[:, 1], a[:, 2])
    assert not np.allclose(a, b)
    np.testing.assert_array_equal(a, train(jax.random.key(1)))


def _np_d2rl_forward(w, x, n_hidden):
    """D2RL's dense MLP in NumPy: h1 = relu(x W0 + b0); h_{i+1} = relu([h_i, x] W_i + b_i); out = h_L W_L + b_L."""
    h = x
    for i in range(n_hidden):
        layer_in = h if i == 0 else np.concatenate([h, x], axis=-1)
        h = np.maximum(layer_in @ np.asarray(w[f"Dense_{i}"]["kernel"], np.float64) + np.asarray(w[f"Dense_{i}"]["bias"]), 0.0)
    return h @ np.asarray(w[f"Dense_{n_hidden}"]["kernel"], np.float64) + np.asarray(w[f"Dense_{n_hidden}"]["bias"])


def test_d2rl_feeds_the_input_to_every_later_hidden_layer_of_actor_and_critics(key):
    """D2RL (Sinha et al., 2020): hidden layers 2..L take [previous layer, input], the output layer the last
    hidden layer alone; the kernels' fan-in (and so the torch-default init bound) includes the input's width."""
    hidden, obs_size, act_size = (16, 12, 8), 5, 2
    obs = jax.random.normal(key, (9, obs_size))
    act = jax.random.uniform(jax.random.key(4), (9, act_size), minval=-1)
    ens = CriticEnsemble(3, 4, hidden, dense_inputs=True)
    params = ens.init(key, obs, act)["params"]["critics"]["MLP_0"]
    x = np.concatenate([np.asarray(obs), np.asarray(act)], axis=1).astype(np.float64)
    fan_ins = [obs_size + act_size, 16 + obs_size + act_size, 12 + obs_size + act_size, 8]
    for i, fan_in in enumerate(fan_ins):
        kernel = np.asarray(params[f"Dense_{i}"]["kernel"])
        assert kernel.shape[1:] == (fan_in, (*hidden, 4)[i])  # (critic, fan-in, width)
        assert np.abs(kernel).max() <= 1 / math.sqrt(fan_in)
    out = np.asarray(ens.apply({"params": {"critics": {"MLP_0": params}}}, obs, act))
    for n in range(3):
        member = jax.tree.map(lambda p: p[n], params)
        np.testing.assert_allclose(out[:, n], _np_d2rl_forward(member, x, len(hidden)), rtol=1e-4, atol=1e-5)
    # the plain network of the same widths is a different function (same names, narrower kernels)
    plain = CriticEnsemble(3, 4, hidden).init(key, obs, act)["params"]["critics"]["MLP_0"]
    assert jax.tree.structure(plain) == jax.tree.structure(params)
    assert plain["Dense_1"]["kernel"].shape[1] == 16

    actor = Actor(action_size=act_size, hidden=(16, 12), dense_inputs=True)
    actor_params = actor.init(key, obs)
    mean, log_std = actor.apply(actor_params, obs)
    expected = _np_d2rl_forward(actor_params["params"]["MLP_0"], np.asarray(obs, np.float64), 2)
    np.testing.assert_allclose(np.asarray(mean), expected[:, :act_size], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(log_std), np.clip(expected[:, act_size:], -20, 2), rtol=1e-4, atol=1e-5)
