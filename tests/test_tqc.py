"""The pure TQC core: its critic loss re-derived in NumPy, purity under jit/vmap/scan, probes, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ACT, OBS, agent_for, jit_update, random_batch, tiny_sac, tiny_tqc, tree_allclose, tree_equal

from tqc_jax import Transition, make_tqc
from tqc_jax.networks import sample_tanh_gaussian


def np_quantile_huber(theta, y, kappa):
    """Vectorised NumPy form of REFERENCE §1's critic loss (the loop form is in test_losses.py)."""
    M = theta.shape[-1]
    tau = (2 * np.arange(1, M + 1) - 1) / (2 * M)
    u = y[:, None, None, :] - theta[:, :, :, None]
    h = np.where(np.abs(u) <= kappa, 0.5 * u**2, kappa * (np.abs(u) - 0.5 * kappa))
    return np.mean(np.abs(tau[None, None, :, None] - (u < 0)) * h)


def _critic_keys(loss_key, dropout):
    """The keys the critic loss draws its next action and (with dropout, DroQ) its target's and critic's masks
    from; the critic as the loss calls it, for each."""
    if not dropout:
        return loss_key, (lambda critic, p, o, a: critic.apply(p, o, a)), (lambda critic, p, o, a: critic.apply(p, o, a))
    action_key, target_key, online_key = jax.random.split(loss_key, 3)
    def with_masks(k):
        return lambda critic, p, o, a: critic.apply(p, o, a, deterministic=False, rngs={"dropout": k})
    return action_key, with_masks(target_key), with_masks(online_key)


@pytest.mark.parametrize("dropout", [0.0, 0.2])
def test_critic_loss_matches_numpy_derivation(key, dropout):
    cfg = tiny_tqc(n_critics=3, n_quantiles=6, n_dropped_per_critic=2, gamma=0.95, critic_dropout=dropout)
    tqc = make_tqc(cfg, OBS, ACT)
    state = tqc.init(key)
    # make the target critic differ from the online one, so using the wrong one is caught
    target = jax.tree.map(lambda x: x + 0.05 * jax.random.normal(key, x.shape), state.target_critic_params)
    batch = random_batch(jax.random.key(1), 12)
    alpha, loss_key = jnp.float32(0.3), jax.random.key(2)
    loss, metrics = jax.jit(tqc.critic_loss)(
        state.critic_params, target, state.actor_params, alpha, state.hparams, batch, loss_key
    )

    action_key, target_critic, online_critic = _critic_keys(loss_key, dropout)
    mean, log_std = tqc.actor.apply(state.actor_params, batch.next_obs)
    next_action, next_log_prob = map(np.asarray, sample_tanh_gaussian(mean, log_std, action_key))
    r, disc = np.asarray(batch.reward), np.asarray(batch.discount)

    def np_loss(target_critic, online_critic):
        next_atoms = np.asarray(target_critic(tqc.critic, target, batch.next_obs, next_action), np.float64)  # (B, N, M)
        kept = np.sort(next_atoms.reshape(12, -1), axis=1)[:, : 3 * (6 - 2)]
        y = r[:, None] + 0.95 * disc[:, None] * (kept - 0.3 * next_log_prob[:, None])
        theta = np.asarray(online_critic(tqc.critic, state.critic_params, batch.obs, batch.action), np.float64)
        return np_quantile_huber(theta, y, 1.0), y, theta

    expected, y, theta = np_loss(target_critic, online_critic)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    if dropout:  # the masks act in the target critic and in the online one, each drawn from its own key
        _, plain, _ = _critic_keys(loss_key, 0.0)
        for other in (np_loss(plain, online_critic), np_loss(target_critic, plain), np_loss(online_critic, target_critic)):
            assert abs(other[0] - expected) > 1e-4 * abs(expected)
    np.testing.assert_allclose(float(metrics["mean_target"]), y.mean(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["mean_q"]), theta.mean(), rtol=1e-5, atol=1e-7)
    # the dropped atoms, per critic, add up to N·d
    np.testing.assert_allclose(float(metrics["dropped_per_critic"].sum()), 3 * 2, rtol=1e-6)


def test_actor_loss_with_critic_dropout_sees_the_updated_critics_through_masks(key):
    """DroQ's actor objective: α log π(a|s) − mean of the just-updated critics' atoms, the critics called with
    their dropout active (masks from the actor's key), not without it."""
    tqc = make_tqc(tiny_tqc(critic_dropout=0.3), OBS, ACT)
    state = tqc.init(key)
    batch = random_batch(jax.random.key(1), 32)
    new, metrics = jax.jit(tqc.update_fn)(state, batch)
    _, _, actor_key = jax.random.split(state.key, 3)
    sample_key, dropout_key = jax.random.split(actor_key)
    mean, log_std = tqc.actor.apply(state.actor_params, batch.obs)
    action, log_prob = sample_tanh_gaussian(mean, log_std, sample_key)
    alpha = float(np.exp(np.asarray(state.log_alpha)))

    def np_actor_loss(**kw):
        atoms = np.asarray(tqc.critic.apply(new.critic_params, batch.obs, action, **kw), np.float64)
        return np.mean(alpha * np.asarray(log_prob, np.float64) - atoms.mean(axis=(1, 2)))

    expected = np_actor_loss(deterministic=False, rngs={"dropout": dropout_key})
    np.testing.assert_allclose(float(metrics["actor_loss"]), expected, rtol=1e-5, atol=1e-6)
    assert abs(np_actor_loss() - expected) > 1e-4 * abs(expected)


def test_no_gradient_reaches_target_critic_or_actor(key):
    tqc = agent_for(tiny_tqc())
    state = tqc.init(key)
    batch = random_batch(key)
    loss = lambda c, t, a: tqc.critic_loss(c, t, a, 0.5, state.hparams, batch, key)[0]  # noqa: E731
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(
        state.critic_params, state.target_critic_params, state.actor_params
    )
    assert any(float(jnp.abs(g).max()) > 0 for g in jax.tree.leaves(grads[0]))
    for g in jax.tree.leaves(grads[1:]):
        assert float(jnp.abs(g).max()) == 0.0


@pytest.mark.parametrize("tau", [0.005, 0.3, 1.0])  # 1: the target is the new critic; 0 is refused
def test_target_update_is_polyak(key, tau):
    tqc = agent_for(tiny_tqc())
    state = tqc.init(key, tqc.hparams._replace(tau=tau))
    state = state._replace(target_critic_params=jax.tree.map(lambda x: x + 1.0, state.target_critic_params))
    new, _ = jit_update(tiny_tqc())(state, random_batch(key))
    expected = jax.tree.map(lambda t, c: (1 - tau) * t + tau * c, state.target_critic_params, new.critic_params)
    assert tree_allclose(new.target_critic_params, expected, rtol=1e-6, atol=1e-7)


def test_update_changes_everything_it_should(key):
    tqc = agent_for(tiny_tqc())
    state = tqc.init(key)
    new, metrics = jit_update(tiny_tqc())(state, random_batch(key))
    for field in ("actor_params", "critic_params", "target_critic_params", "log_alpha"):
        assert not tree_equal(getattr(state, field), getattr(new, field)), field
    assert int(new.step) == 1 and not tree_equal(state.key, new.key)
    expected = {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "mean_q", "mean_target",
                "dropped_per_critic", "n_kept_atoms"}
    assert expected <= set(metrics)
    assert metrics["dropped_per_critic"].shape == (3,)


def test_jit_equals_eager(key):
    tqc = agent_for(tiny_tqc())
    state, batch = tqc.init(key), random_batch(key)
    eager_state, eager_metrics = tqc.update_fn(state, batch)
    jit_state, jit_metrics = jit_update(tiny_tqc())(state, batch)
    assert tree_allclose(eager_state, jit_state, rtol=1e-5, atol=1e-6)
    assert tree_allclose(eager_metrics, jit_metrics, rtol=1e-5, atol=1e-6)


def test_vmap_over_seeds(key):
    tqc = agent_for(tiny_tqc())
    states = jax.vmap(tqc.init)(jax.random.split(key, 4))
    batch = random_batch(jax.random.key(7))
    update = jax.jit(jax.vmap(tqc.update_fn, in_axes=(0, None)))
    new, _ = update(states, batch)
    kernels = np.asarray(new.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"])  # (4, obs, width)
    for i in range(4):
        for j in range(i + 1, 4):
            assert not np.allclose(kernels[i], kernels[j])
    # the same key is the same run
    again, _ = update(jax.vmap(tqc.init)(jax.random.split(key, 4)), batch)
    assert tree_equal(new, again)
    # a vmapped member equals the same seed run alone
    alone, _ = jit_update(tiny_tqc())(tqc.init(jax.random.split(key, 4)[2]), batch)
    assert tree_allclose(jax.tree.map(lambda x: x[2], new), alone, rtol=1e-5, atol=1e-6)


def test_vmap_over_hyperparameters_is_one_program(key):
    tqc = make_tqc(tiny_tqc(n_quantiles=6), OBS, ACT)
    traces = []

    def counted(state, batch):
        traces.append(1)
        return tqc.update_fn(state, batch)

    lrs = jnp.array([1e-4, 1e-3, 1e-2])
    drops = jnp.array([0.0, 1.0, 3.0])
    states = jax.vmap(lambda lr, d: tqc.init(key, tqc.hparams._replace(critic_lr=lr, n_dropped_per_critic=d)))(lrs, drops)
    update = jax.jit(jax.vmap(counted, in_axes=(0, None)))
    new, metrics = update(states, random_batch(key))
    new, metrics = update(new, random_batch(jax.random.key(1)))
    assert len(traces) == 1 and update._cache_size() == 1
    np.testing.assert_array_equal(metrics["n_kept_atoms"], [18, 15, 9])  # N·M − N·d with N=3, M=6
    # a larger critic learning rate moves the critic further from the shared initialisation
    moved = [float(sum(jnp.abs(a - b).sum() for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[i], new.critic_params)),
                                                             jax.tree.leaves(tqc.init(key).critic_params))))
             for i in range(3)]
    assert moved[0] < moved[1] < moved[2]


def test_scan_of_updates_traces_once_and_does_not_grow(key):
    tqc = make_tqc(tiny_tqc(), OBS, ACT)
    traces = []

    def counted(state, batch):
        traces.append(1)
        return tqc.update_fn(state, batch)

    def scanned(state, batches):
        return jax.lax.scan(counted, state, batches)

    def unrolled(state, batches):
        out = []
        for i in range(batches.reward.shape[0]):
            state, m = tqc.update_fn(state, jax.tree.map(lambda x: x[i], batches))
            out.append(m)
        return state, out

    state = tqc.init(key)
    run = jax.jit(scanned)
    batches32 = random_batch(key, lead=(32,))
    new, metrics = run(state, batches32)
    run(new, random_batch(jax.random.key(5), lead=(32,)))
    assert len(traces) == 1 and run._cache_size() == 1
    assert metrics["critic_loss"].shape == (32,) and int(new.step) == 32

    # the compiled program of a scan is the same size at 4 and 32 updates; an unrolled loop grows with them
    def program_size(fn, n):
        return len(jax.jit(fn).lower(state, random_batch(key, lead=(n,))).as_text())

    assert program_size(scanned, 32) < 1.05 * program_size(scanned, 4)
    assert program_size(unrolled, 8) > 3 * program_size(unrolled, 2)


def test_probe_constant_reward_converges_to_r_over_one_minus_gamma(key):
    """r = 1, γ = 0.9, α = 0, never terminal: every atom's fixed point is r / (1 − γ) = 10."""
    cfg = tiny_tqc(n_critics=2, n_quantiles=5, n_dropped_per_critic=1, gamma=0.9, tau=0.05, critic_lr=1e-3,
                   actor_lr=1e-3, autotune_alpha=False, init_alpha=0.0)
    tqc = make_tqc(cfg, OBS, ACT)
    b = random_batch(jax.random.key(1), 64, lead=(3000,))
    batches = b._replace(reward=jnp.ones_like(b.reward), discount=jnp.ones_like(b.discount))
    state, metrics = jax.jit(lambda s, bs: jax.lax.scan(tqc.update_fn, s, bs))(tqc.init(key), batches)
    np.testing.assert_allclose(float(metrics["mean_q"][-100:].mean()), 10.0, atol=0.3)
    test = random_batch(jax.random.key(9), 256)
    q = tqc.critic.apply(state.critic_params, test.obs, test.action)
    np.testing.assert_allclose(float(q.mean()), 10.0, atol=0.3)


def test_probe_one_step_bandit_actor_finds_best_action(key):
    """One-step task, r = −‖a − a*‖²: the critic learns the bowl, the actor its bottom."""
    best = jnp.array([0.5, -0.3])
    cfg = tiny_tqc(n_critics=2, n_quantiles=5, n_dropped_per_critic=0, critic_lr=1e-3, actor_lr=1e-3,
                   autotune_alpha=False, init_alpha=0.01)
    tqc = make_tqc(cfg, OBS, ACT)
    b = random_batch(jax.random.key(3), 128, lead=(2000,))
    batches = b._replace(reward=-jnp.sum((b.action - best) ** 2, axis=-1), discount=jnp.zeros_like(b.discount))
    state, _ = jax.jit(lambda s, bs: jax.lax.scan(tqc.update_fn, s, bs))(tqc.init(key), batches)
    actions = tqc.act(state.actor_params, jax.random.normal(jax.random.key(4), (64, OBS)), deterministic=True)
    np.testing.assert_allclose(np.asarray(actions).mean(0), best, atol=0.1)
    assert float(jnp.abs(actions - best).max()) < 0.2


def test_truncation_lowers_the_estimate(key):
    """More atoms dropped, more pessimism: on the same data mean Q falls as d grows."""
    tqc = make_tqc(tiny_tqc(n_critics=2, n_quantiles=10, gamma=0.9, tau=0.05, critic_lr=1e-3), OBS, ACT)
    b = random_batch(jax.random.key(1), 64, lead=(600,))
    batches = b._replace(discount=jnp.ones_like(b.discount))
    states = jax.vmap(lambda d: tqc.init(key, tqc.hparams._replace(n_dropped_per_critic=d)))(jnp.array([0.0, 3.0, 6.0]))
    _, metrics = jax.jit(jax.vmap(lambda s: jax.lax.scan(tqc.update_fn, s, batches)))(states)
    q = np.asarray(metrics["mean_q"][:, -50:].mean(1))
    assert q[0] > q[1] > q[2]


def test_truncate_actor_uses_the_kept_atoms(key):
    obs, batch = jnp.ones((4, OBS)), random_batch(key, 4)
    state = agent_for(tiny_tqc()).init(key)
    _, m_plain = jit_update(tiny_tqc())(state, batch)
    _, m_trunc = jit_update(tiny_tqc(truncate_actor=True))(state, batch)
    assert float(m_trunc["actor_loss"]) > float(m_plain["actor_loss"])  # −(smaller mean) is a larger loss
    assert obs.shape == (4, OBS)
    # a Python int drop count (static: no mask), as a user adjusting d from Python passes it: the same update as
    # the traced one (it used to fail on the missing mask). The state is closed over, so the int stays a Python int
    # inside the jitted update, as in an eager call (which runs op by op: about 8 s on 2 CPU cores, this 1 s)
    tqc = agent_for(tiny_tqc(truncate_actor=True))
    as_int = state._replace(hparams=state.hparams._replace(n_dropped_per_critic=int(state.hparams.n_dropped_per_critic)))
    _, m_int = jax.jit(lambda b: tqc.update_fn(as_int, b))(batch)
    np.testing.assert_allclose(float(m_int["actor_loss"]), float(m_trunc["actor_loss"]), rtol=1e-5)


def test_act_shapes_bounds_and_determinism(key):
    tqc = agent_for(tiny_tqc())
    params = tqc.init(key).actor_params
    obs = jax.random.normal(key, (10, OBS)) * 10
    a = tqc.act(params, obs, key)
    assert a.shape == (10, ACT) and float(jnp.abs(a).max()) <= 1.0
    assert tqc.act(params, obs[0], key).shape == (ACT,)
    assert not np.allclose(a, tqc.act(params, obs, jax.random.key(1)))
    np.testing.assert_array_equal(tqc.act(params, obs, deterministic=True), tqc.act(params, obs, deterministic=True))
    with pytest.raises(ValueError, match="PRNG key"):
        tqc.act(params, obs)
    assert tqc.act(params, obs.reshape(2, 5, OBS), deterministic=True).shape == (2, 5, ACT)  # any leading axes
    with pytest.raises(ValueError, match=rf"obs has shape \(10, {OBS + 1}\); act expects .* obs_size={OBS}"):
        tqc.act(params, jnp.zeros((10, OBS + 1)), deterministic=True)  # not Flax's scope error
    jitted = jax.jit(tqc.act, static_argnames="deterministic")  # as the docstring says
    np.testing.assert_array_equal(jitted(params, obs, deterministic=True), tqc.act(params, obs, deterministic=True))


@pytest.mark.parametrize(
    "field,shape",
    [("obs", (16, OBS + 1)), ("action", (16, ACT + 3)), ("reward", (16, 1)), ("discount", (15,)), ("next_obs", (16,))],
)
def test_mismatched_batch_is_a_clear_error(key, field, shape):
    tqc = agent_for(tiny_tqc())
    batch = random_batch(key)._replace(**{field: jnp.zeros(shape)})
    for update in (tqc.update_fn, jax.jit(tqc.update_fn)):
        with pytest.raises(ValueError, match=rf"batch\.{field} has shape \({shape[0]}"):
            update(tqc.init(key), batch)


def test_hparams_of_the_wrong_algorithm_are_refused(key):
    tqc = agent_for(tiny_tqc())
    with pytest.raises(ValueError, match="hparams must have the fields"):
        tqc.init(key, tqc.hparams._replace(n_dropped_per_critic=None))
    # under vmap too, naming what was given (its structure), not printing tracers
    with pytest.raises(ValueError, match=r"got a dict of structure PyTreeDef\(\{'gamma': \*\}\)") as caught:
        jax.vmap(tqc.init)(jax.random.split(key, 2), {"gamma": jnp.full(2, 0.9)})
    assert "Tracer" not in str(caught.value)


def test_not_a_transition_is_a_clear_error(key):
    tqc = agent_for(tiny_tqc())
    with pytest.raises(ValueError, match="missing"):
        tqc.update_fn(tqc.init(key), {"obs": jnp.zeros((4, OBS))})


def test_state_round_trips_through_donation(key):
    tqc = agent_for(tiny_tqc())
    step = jax.jit(tqc.update_fn, donate_argnums=0)
    state = tqc.init(key)
    for i in range(3):
        state, _ = step(state, random_batch(jax.random.key(i)))
    assert int(state.step) == 3
    assert isinstance(random_batch(key), Transition)


@pytest.mark.parametrize("algo", ["tqc", "sac"])
def test_policy_delay_steps_the_actor_in_every_dth_update_only(key, algo):
    """policy_delay=3: updates 1 and 2 step the critics exactly as policy_delay=1 would and leave the actor, the
    temperature and their optimisers untouched; update 3 is policy_delay=1's update of the same state."""
    make_cfg = tiny_tqc if algo == "tqc" else tiny_sac
    delayed, every = jit_update(make_cfg(policy_delay=3)), jit_update(make_cfg())
    state = agent_for(make_cfg(policy_delay=3)).init(key)
    actor_fields = ("actor_params", "actor_opt_state", "log_alpha", "alpha_opt_state")
    for i in range(6):
        batch = random_batch(jax.random.key(10 + i))
        new, metrics = delayed(state, batch)
        ref, ref_metrics = every(state, batch)
        if i % 3 == 2:
            assert tree_allclose(new, ref, rtol=1e-6, atol=1e-7)
            for name in ("actor_loss", "alpha_loss", "entropy", "critic_loss"):
                np.testing.assert_allclose(metrics[name], ref_metrics[name], rtol=1e-6, atol=1e-7)
            assert float(metrics["actor_updated"]) == 1.0
        else:
            for field in actor_fields:
                assert tree_equal(getattr(new, field), getattr(state, field)), (i, field)
            for field in ("critic_params", "target_critic_params", "critic_opt_state", "step", "key"):
                assert tree_allclose(getattr(new, field), getattr(ref, field), rtol=1e-6, atol=1e-7), (i, field)
            np.testing.assert_allclose(metrics["critic_loss"], ref_metrics["critic_loss"], rtol=1e-6)
            assert float(metrics["actor_updated"]) == 0.0 and float(metrics["actor_loss"]) == 0.0
        state = new
    assert int(state.step) == 6


@pytest.mark.parametrize("algo", ["tqc", "sac"])
def test_scan_updates_in_groups_equals_scanning_update_fn(key, algo):
    """scan_updates with policy_delay 3 over 6 batches (two groups of 3, no cond) gives update_fn's scan: the same
    state and per-update metrics, the actor stepping in updates 3 and 6; over 4 batches (not a multiple of 3) it
    is update_fn's scan as it is; with lanes, each lane is that seed alone."""
    make_cfg = tiny_tqc if algo == "tqc" else tiny_sac
    agent = agent_for(make_cfg(policy_delay=3))
    state = agent.init(key)
    for k in (6, 4):
        batches = random_batch(jax.random.key(20 + k), lead=(k,))
        grouped, grouped_metrics = jax.jit(agent.scan_updates)(state, batches)
        ref, ref_metrics = jax.jit(lambda s, b: jax.lax.scan(agent.update_fn, s, b))(state, batches)
        assert tree_allclose(grouped, ref, rtol=1e-6, atol=1e-7), k
        assert set(grouped_metrics) == set(ref_metrics)
        for name in ref_metrics:
            assert grouped_metrics[name].shape == ref_metrics[name].shape and ref_metrics[name].shape[0] == k, name
            np.testing.assert_allclose(grouped_metrics[name], ref_metrics[name], rtol=1e-6, atol=1e-7, err_msg=name)
        assert int(grouped.step) == k
    np.testing.assert_array_equal(grouped_metrics["actor_updated"], [0, 0, 1, 0])
    batches = random_batch(jax.random.key(7), lead=(6,))
    keys = jax.random.split(key, 2)
    lanes, lane_metrics = jax.jit(jax.vmap(agent.scan_updates, in_axes=(0, None)))(jax.vmap(agent.init)(keys), batches)
    alone, alone_metrics = jax.jit(agent.scan_updates)(agent.init(keys[1]), batches)
    assert tree_allclose(jax.tree.map(lambda x: x[1], lanes), alone, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(lane_metrics["actor_updated"][1], [0, 0, 1, 0, 0, 1])
    np.testing.assert_allclose(lane_metrics["actor_loss"][1], alone_metrics["actor_loss"], rtol=1e-5, atol=1e-6)


def executed(jaxpr, name: str) -> int:
    """How many `name` equations one run of the program executes: a scan's body times its length, a cond's
    costliest branch, any other inner program once."""
    total = 0
    for eqn in jaxpr.eqns:
        total += eqn.primitive.name == name
        subs = [p.jaxpr if hasattr(p, "jaxpr") else p for v in eqn.params.values()
                for p in (v if isinstance(v, (tuple, list)) else (v,)) if hasattr(p, "eqns") or hasattr(p, "jaxpr")]
        counts = [executed(sub, name) for sub in subs]
        if eqn.primitive.name == "scan":
            total += eqn.params["length"] * sum(counts)
        elif eqn.primitive.name == "cond":
            total += max(counts)
        else:
            total += sum(counts)
    return total


def test_scan_updates_in_groups_skips_the_actor_by_structure_also_under_vmap(key):
    """The grouped scan needs no cond, and over lanes (a vmap, where update_fn's cond becomes a select that runs
    both branches) it executes fewer matrix products than update_fn's scan: the critic-only updates do not
    hold the actor's; vmapping it adds none."""
    agent = agent_for(tiny_tqc(policy_delay=4))
    state, batches = agent.init(key), random_batch(jax.random.key(1), lead=(8,))
    states = jax.vmap(agent.init)(jax.random.split(key, 2))
    plain = lambda s, b: jax.lax.scan(agent.update_fn, s, b)  # noqa: E731
    grouped_one = jax.make_jaxpr(agent.scan_updates)(state, batches).jaxpr
    grouped_lanes = jax.make_jaxpr(jax.vmap(agent.scan_updates, in_axes=(0, None)))(states, batches).jaxpr
    plain_one = jax.make_jaxpr(plain)(state, batches).jaxpr
    plain_lanes = jax.make_jaxpr(jax.vmap(plain, in_axes=(0, None)))(states, batches).jaxpr
    assert executed(grouped_one, "cond") == 0 and executed(plain_one, "cond") == 8
    dots = {name: executed(j, "dot_general") for name, j in
            [("grouped_one", grouped_one), ("grouped_lanes", grouped_lanes), ("plain_lanes", plain_lanes)]}
    assert dots["grouped_lanes"] == dots["grouped_one"] < dots["plain_lanes"], dots


def test_policy_delay_under_vmap_and_the_scan_mean(key):
    """Lanes (a batched step counter makes the cond a select) give each seed's own run; a scan's mean of the actor
    metrics is over the updates whose actor stepped, the other metrics over all."""
    from tqc_jax.agent import mean_metrics

    cfg = tiny_tqc(policy_delay=2)
    tqc, update = agent_for(cfg), jit_update(cfg)
    keys = jax.random.split(key, 2)
    batches = random_batch(jax.random.key(3), lead=(4,))
    lanes, lane_metrics = jax.jit(jax.vmap(lambda s: jax.lax.scan(tqc.update_fn, s, batches)))(jax.vmap(tqc.init)(keys))
    alone, per_update = tqc.init(keys[1]), []
    for i in range(4):
        alone, m = update(alone, jax.tree.map(lambda x: x[i], batches))
        per_update.append(m)
    assert tree_allclose(jax.tree.map(lambda x: x[1], lanes), alone, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(lane_metrics["actor_updated"][1], [0.0, 1.0, 0.0, 1.0])
    means = mean_metrics(jax.tree.map(lambda x: x[1], lane_metrics))
    np.testing.assert_allclose(means["actor_loss"], np.mean([per_update[1]["actor_loss"], per_update[3]["actor_loss"]]),
                               rtol=1e-5)
    np.testing.assert_allclose(means["critic_loss"], np.mean([m["critic_loss"] for m in per_update]), rtol=1e-5)
    np.testing.assert_allclose(means["actor_updated"], 0.5)
    none = mean_metrics({"actor_loss": jnp.zeros(3), "actor_updated": jnp.zeros(3)})
    assert float(none["actor_loss"]) == 0.0  # no actor step in the scan: 0, not NaN


def test_hparams_values_are_checked_at_init(key):
    """A concrete value out of range is refused by name; d must leave at least one pooled atom (d >= M made the
    critic loss exactly 0: critics that silently stopped learning)."""
    tqc = agent_for(tiny_tqc())
    m = tiny_tqc().n_quantiles
    n = tiny_tqc().n_critics
    bound = f"{m - 0.5 / n:g}"
    for field, value, match in [("n_dropped_per_critic", float(m), rf"hparams.n_dropped_per_critic={float(m)!r} is invalid: must be >= 0 and < {bound}"),
                                ("n_dropped_per_critic", -1.0, r"n_dropped_per_critic=-1.0 is invalid"),
                                ("gamma", 1.5, r"hparams.gamma=1.5 is invalid: must be in \[0.0, 1.0\)"),
                                ("tau", -1.0, r"hparams.tau=-1.0 is invalid"),
                                ("critic_lr", jnp.array([1e-3, 3e-4]), r"hparams.critic_lr has shape \(2,\): one state "
                                 r"takes scalars; for one value per seed, vmap init")]:
        with pytest.raises(ValueError, match=match):
            tqc.init(key, tqc.hparams._replace(**{field: value}))
    # in range: the largest d that keeps one atom, as a Python float or a 0-d array
    state = tqc.init(key, tqc.hparams._replace(n_dropped_per_critic=m - 1.0, critic_lr=jnp.asarray(1e-3)))
    assert float(state.hparams.n_dropped_per_critic) == m - 1.0
    # under vmap the values are traced: the caller's to check, and the init still runs; stacked values checked apart
    jax.vmap(lambda d: tqc.init(key, tqc.hparams._replace(n_dropped_per_critic=d)))(jnp.array([0.0, 1.0]))
    from tqc_jax.agent import check_hparams_values

    stacked = tqc.hparams._replace(n_dropped_per_critic=jnp.array([1.0, m - 0.5 / n]))  # round(n·d) = n·m: none kept
    with pytest.raises(ValueError, match=rf"n_dropped_per_critic={m - 1}\.83\d* is invalid"):  # float32 of 4.833
        check_hparams_values(stacked, n, m, scalar=False)
    check_hparams_values(tqc.hparams._replace(n_dropped_per_critic=jnp.array([1.0, m - 1.0])), n, m, scalar=False)


def test_numpy_scalars_are_taken_where_python_numbers_are(key):
    """np.prod(space.shape) for the sizes, NumPy scalars in the config: the same agent as Python numbers give."""
    cfg = tiny_tqc(gamma=np.float32(0.98), n_critics=np.int64(3), critic_hidden=tuple(np.array([32, 32])),
                   critic_layer_norm=np.bool_(False))
    assert cfg == tiny_tqc(gamma=float(np.float32(0.98)))
    assert type(cfg.n_critics) is int and all(type(w) is int for w in cfg.critic_hidden)
    tqc = make_tqc(cfg, np.prod((OBS,)), np.int32(ACT))
    plain = make_tqc(tiny_tqc(gamma=float(np.float32(0.98))), OBS, ACT)
    assert tree_equal(tqc.init(key), plain.init(key))
    with pytest.raises(ValueError, match=r"obs_size=2.5 is invalid: must be a positive integer \(got float\)"):
        make_tqc(cfg, 2.5, ACT)
