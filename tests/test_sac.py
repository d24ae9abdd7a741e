"""The SAC baseline: clipped double-Q target re-derived in NumPy, the same contract as TQC, a probe."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ACT, OBS, agent_for, jit_update, random_batch, tiny_sac

from tqc_jax.networks import sample_tanh_gaussian


@pytest.mark.parametrize("dropout", [0.0, 0.2])
def test_critic_loss_matches_numpy_derivation(key, dropout):
    cfg = tiny_sac(gamma=0.97, critic_dropout=dropout)
    sac = agent_for(cfg)
    state = sac.init(key)
    target = jax.tree.map(lambda x: x + 0.05 * jax.random.normal(key, x.shape), state.target_critic_params)
    batch = random_batch(jax.random.key(1), 10)
    alpha, loss_key = jnp.float32(0.2), jax.random.key(2)
    loss, metrics = jax.jit(sac.critic_loss)(
        state.critic_params, target, state.actor_params, alpha, state.hparams, batch, loss_key
    )
    if dropout:  # DroQ: the next action, the target's masks and the critics' masks from three keys
        action_key, target_key, online_key = jax.random.split(loss_key, 3)
        kw = lambda k: dict(deterministic=False, rngs={"dropout": k})  # noqa: E731
    else:
        action_key, target_key, online_key = loss_key, None, None
        kw = lambda k: {}  # noqa: E731
    mean, log_std = sac.actor.apply(state.actor_params, batch.next_obs)
    next_action, next_log_prob = map(np.asarray, sample_tanh_gaussian(mean, log_std, action_key))
    next_q = np.asarray(sac.critic.apply(target, batch.next_obs, next_action, **kw(target_key)))[..., 0].min(axis=1)
    y = np.asarray(batch.reward) + 0.97 * np.asarray(batch.discount) * (next_q - 0.2 * next_log_prob)
    q = np.asarray(sac.critic.apply(state.critic_params, batch.obs, batch.action, **kw(online_key)))[..., 0]  # (B, 2)
    expected = sum(0.5 * np.mean((q[:, n] - y) ** 2) for n in range(2))
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["mean_target"]), y.mean(), rtol=1e-5, atol=1e-6)
    if dropout:  # not the loss of the critics without their masks
        q_plain = np.asarray(sac.critic.apply(state.critic_params, batch.obs, batch.action))[..., 0]
        assert abs(sum(0.5 * np.mean((q_plain[:, n] - y) ** 2) for n in range(2)) - expected) > 1e-4 * expected


def test_same_contract_as_tqc(key):
    sac = agent_for(tiny_sac())
    states = jax.vmap(sac.init)(jax.random.split(key, 3))
    update = jax.jit(jax.vmap(lambda s, b: jax.lax.scan(sac.update_fn, s, b), in_axes=(0, None)))
    new, metrics = update(states, random_batch(key, lead=(5,)))
    assert metrics["critic_loss"].shape == (3, 5)
    assert {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "mean_q", "mean_target"} <= set(metrics)
    np.testing.assert_array_equal(new.step, [5, 5, 5])
    action = sac.act(jax.tree.map(lambda x: x[0], new.actor_params), jnp.zeros((4, OBS)), deterministic=True)
    assert action.shape == (4, ACT)


def test_probe_constant_reward(key):
    cfg = tiny_sac(gamma=0.9, tau=0.05, critic_lr=1e-3, autotune_alpha=False, init_alpha=0.0)
    sac = agent_for(cfg)
    b = random_batch(jax.random.key(1), 64, lead=(2500,))
    batches = b._replace(reward=jnp.ones_like(b.reward), discount=jnp.ones_like(b.discount))
    _, metrics = jax.jit(lambda s, bs: jax.lax.scan(sac.update_fn, s, bs))(sac.init(key), batches)
    np.testing.assert_allclose(float(metrics["mean_q"][-100:].mean()), 10.0, atol=0.3)


def test_single_update_is_finite(key):
    sac = agent_for(tiny_sac())
    state, metrics = jit_update(tiny_sac())(sac.init(key), random_batch(key))
    assert np.isfinite(float(metrics["critic_loss"])) and int(state.step) == 1


def test_a_truncation_size_is_refused_by_name_for_sac(key):
    """SAC has no atoms: an n_dropped_per_critic in its hparams is not a range error about quantiles."""
    sac = agent_for(tiny_sac())
    with pytest.raises(ValueError, match=r"hparams.n_dropped_per_critic=3.0 does not apply to this algorithm"):
        sac.init(key, sac.hparams._replace(n_dropped_per_critic=3.0))
    with pytest.raises(ValueError, match=r"hparams.gamma=1.5 is invalid"):
        sac.init(key, sac.hparams._replace(gamma=1.5))


@pytest.mark.parametrize("make", ["sac", "tqc"])
def test_d2rl_reaches_both_algorithms_networks(key, make):
    """algo.d2rl builds D2RL's dense networks in SAC as in TQC: the second layers' kernels take [h, input] (32 +
    OBS rows for the actor, 32 + OBS + ACT for every critic), and an update with them stays finite."""
    from conftest import tiny_tqc

    cfg = tiny_sac(d2rl=True) if make == "sac" else tiny_tqc(d2rl=True)
    agent = agent_for(cfg)
    state = agent.init(key)
    actor = state.actor_params["params"]["MLP_0"]
    critic = state.critic_params["params"]["critics"]["MLP_0"]
    assert actor["Dense_1"]["kernel"].shape == (32 + OBS, 32) and actor["Dense_2"]["kernel"].shape == (32, 2 * ACT)
    n = critic["Dense_0"]["kernel"].shape[0]
    assert critic["Dense_1"]["kernel"].shape == (n, 32 + OBS + ACT, 32)
    _, metrics = jit_update(cfg)(state, random_batch(jax.random.key(1)))
    assert all(np.isfinite(np.asarray(v)).all() for v in metrics.values())
