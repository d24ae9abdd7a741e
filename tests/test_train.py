"""The on-device loop: transitions reach the buffer with the right final obs and discounts,
one compiled iteration, and a short pendulum run clearly beats a random policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tree_equal
from test_envs import Scripted

import envs
from envs.wrappers import AutoResetWrapper, EpisodeWrapper, VmapWrapper
from tqc_jax import TQCConfig, buffer, make_tqc
from tqc_jax.train import TrainConfig, compile_concurrently, make_trainer

SMALL = TQCConfig(n_critics=2, n_quantiles=10, critic_hidden=(32, 32), actor_hidden=(32, 32))


def scripted_trainer(**overrides):
    kw = dict(num_envs=4, unroll_length=5, updates_per_step=0.2, batch_size=8, buffer_capacity=1000,
              warmup_steps=10_000, learning_starts=0, normalize_obs=False)
    kw.update(overrides)
    cfg = TrainConfig(**kw)
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(Scripted(), episode_length=3), cfg.num_envs))
    agent = make_tqc(SMALL, Scripted.observation_size, Scripted.action_size)
    return cfg, make_trainer(env, env, agent, cfg, eval_episode_length=3)


def test_buffer_gets_true_final_obs_and_discounts():
    """... and reward_scale (2.5 here) scales the stored rewards, not the episode returns reported."""
    cfg, trainer = scripted_trainer(reward_scale=2.5)
    state = trainer.init(jax.random.key(0))
    for _ in range(6):
        state, metrics = trainer.iteration(state)
    data = buffer.view(state.buffer)
    n = int(state.buffer.size)
    assert n == 6 * cfg.env_steps_per_iteration
    obs, next_obs = np.asarray(data.obs)[:n], np.asarray(data.next_obs)[:n]
    action, discount = np.asarray(data.action)[:n, 0], np.asarray(data.discount)[:n]
    # every transition moves one step within ONE episode: step count +1, same episode id
    np.testing.assert_array_equal(next_obs[:, 0], obs[:, 0] + 1)
    np.testing.assert_array_equal(next_obs[:, 1], obs[:, 1])
    terminated = action > 0.5  # the scripted env terminates on such actions
    truncated = ~terminated & (next_obs[:, 0] == 3)  # the time limit, 3 steps
    assert terminated.any() and truncated.any()
    np.testing.assert_array_equal(discount[terminated], 0.0)
    np.testing.assert_array_equal(discount[~terminated], 1.0)  # truncations bootstrap
    np.testing.assert_array_equal(np.asarray(data.reward)[:n], 2.5 * next_obs[:, 0])  # the env's reward: its step
    assert float(metrics["episodes_finished"]) > 0
    # the last iteration's episodes: one ending at step L returned 1 + ... + L, unscaled
    last = slice(n - cfg.env_steps_per_iteration, n)
    lengths = next_obs[last, 0][(terminated | truncated)[last]]
    assert len(lengths) == int(metrics["episodes_finished"])
    assert float(metrics["episode_return"]) == pytest.approx(np.mean(lengths * (lengths + 1) / 2))


def test_iteration_compiles_once_and_learns_after_learning_starts():
    cfg, trainer = scripted_trainer(learning_starts=40)
    state = trainer.init(jax.random.key(1))
    def host(tree):
        return jax.tree.map(lambda x: np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(
            x.dtype, jax.dtypes.prng_key) else x), tree)

    initial_agent = host(state.agent)
    learning = []
    for i in range(5):
        state, metrics = trainer.iteration(state)
        learning.append(bool(metrics["learning"]))
        if i == 0:  # before learning starts the updates are computed and dropped: the learner is bitwise unchanged
            jax.tree.map(np.testing.assert_array_equal, host(state.agent), initial_agent)
            assert all(float(metrics[k]) == 0.0 for k in ("critic_loss", "actor_loss"))
    assert trainer.iteration._cache_size() == 1
    assert learning == [False, True, True, True, True]  # 20 env steps per iteration; starts at 40
    assert int(state.agent.step) == 4 * cfg.updates_per_iteration
    assert cfg.replay_ratio == pytest.approx(1 * 8 / 20)



def test_collect_is_the_iteration_without_its_updates():
    """trainer.collect (what a benchmark times as the env share) writes what the iteration writes, learns nothing."""
    cfg, trainer = scripted_trainer(learning_starts=0)
    collected, counts = trainer.collect(trainer.init(jax.random.key(3)))
    full, metrics = trainer.iteration(trainer.init(jax.random.key(3)))
    for name in ("episodes_finished", "episode_return_sum", "nonfinite_at"):  # the counts a row adds up
        np.testing.assert_array_equal(counts[name], metrics[name])
    assert bool(metrics["learning"]) and int(full.agent.step) == cfg.updates_per_iteration
    assert int(collected.agent.step) == 0 and int(collected.env_steps) == cfg.env_steps_per_iteration
    for a, b in zip(jax.tree.leaves(buffer.view(collected.buffer)), jax.tree.leaves(buffer.view(full.buffer))):
        np.testing.assert_array_equal(a, b)  # the same transitions
    jax.tree.map(np.testing.assert_array_equal, collected.obs_stats, full.obs_stats)  # the same normaliser


def test_concurrently_compiled_programs_give_the_jitted_results():
    _, trainer = scripted_trainer(learning_starts=20)
    compiled = compile_concurrently(trainer, jax.random.key(3))
    assert all(f.compiled is not None for f in (compiled.init, compiled.iteration, compiled.evaluate))
    a, b = trainer.init(jax.random.key(3)), compiled.init(jax.random.key(3))
    for _ in range(3):  # before and after learning starts
        a, metrics_a = trainer.iteration(a)
        b, metrics_b = compiled.iteration(b)
    for x, y in zip(jax.tree.leaves((a, metrics_a)), jax.tree.leaves((b, metrics_b))):
        np.testing.assert_array_equal(np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x),
                                      np.asarray(jax.random.key_data(y) if jnp.issubdtype(y.dtype, jax.dtypes.prng_key) else y))
    key = jax.random.fold_in(jax.random.key(4), 7)
    ev_a, ev_b = trainer.evaluate(a.agent, a.obs_stats, key), compiled.evaluate(b.agent, b.obs_stats, key)
    assert jax.tree.map(float, ev_a) == jax.tree.map(float, ev_b)
    # the shapes from jax.eval_shape were those of the real state: no call fell back to jit
    assert all(f.compiled is not None for f in (compiled.init, compiled.iteration, compiled.evaluate))
    assert compiled.iteration.jitted._cache_size() == 1  # only the reference calls above went through jit


def test_a_precompiled_program_falls_back_to_jit_for_other_argument_types():
    from tqc_jax.train import _Compiled

    jitted = jax.jit(lambda x: x * 2.0)
    program = _Compiled(jitted, jitted.lower(jnp.zeros(3)).compile())
    np.testing.assert_array_equal(program(jnp.ones(3)), 2.0)
    assert program.compiled is not None and jitted._cache_size() == 0
    with pytest.warns(UserWarning, match="compiled for ahead of time"):
        np.testing.assert_array_equal(program(jnp.ones(4)), 2.0)  # another shape: compiled by jit instead
    assert program.compiled is None and jitted._cache_size() == 1


def test_evaluate_can_go_on_compiling_while_training_starts():
    """wait_for_evaluate=False: init and iteration are compiled on return; evaluate finishes in the background,
    then gives the jitted result, and a call before it is ready waits for it instead of failing."""
    from tqc_jax.train import ready

    _, trainer = scripted_trainer(learning_starts=20)
    compiled = compile_concurrently(trainer, jax.random.key(3), wait_for_evaluate=False)
    assert compiled.init.compiled is not None and compiled.iteration.compiled is not None
    state, _ = compiled.iteration(compiled.init(jax.random.key(3)))  # runs while evaluate may still compile
    key = jax.random.fold_in(jax.random.key(4), 7)
    ev = compiled.evaluate(state.agent, state.obs_stats, key)  # waits for the compile if it is not done
    assert ready(compiled.evaluate) and compiled.evaluate.jitted._cache_size() == 0  # the AOT program ran
    assert jax.tree.map(float, ev) == jax.tree.map(float, trainer.evaluate(state.agent, state.obs_stats, key))
    assert ready(trainer.evaluate)  # a plain jit function counts as ready


def test_evaluate_is_traced_before_training_starts_and_only_compiled_beside_it():
    """Tracing holds the GIL, so evaluate's lowering must not run beside training (it stalled the iteration
    on a GPU): with wait_for_evaluate=False it is traced in the caller's thread before the call returns."""
    import threading

    _, trainer = scripted_trainer(learning_starts=20)
    traced_in = []

    def evaluate(agent_state, stats, key):
        traced_in.append(threading.current_thread())
        return trainer.evaluate(agent_state, stats, key)

    timings = {}
    compiled = compile_concurrently(trainer._replace(evaluate=jax.jit(evaluate)), jax.random.key(3),
                                    wait_for_evaluate=False, timings=timings)
    assert traced_in == [threading.current_thread()]  # traced once, here, before returning
    state = compiled.init(jax.random.key(3))
    key = jax.random.fold_in(jax.random.key(4), 7)
    ev = compiled.evaluate(state.agent, state.obs_stats, key)
    assert traced_in == [threading.current_thread()]  # the call ran the compiled program, no second trace
    assert timings["evaluate_compiled_s"] >= timings["iteration_compiled_s"]  # compiled after the iteration
    assert jax.tree.map(float, ev) == jax.tree.map(float, trainer.evaluate(state.agent, state.obs_stats, key))


def test_a_program_compiling_in_the_background_is_not_ready_and_a_call_waits_for_it():
    from concurrent.futures import Future

    from tqc_jax.train import _Compiled, ready

    jitted = jax.jit(lambda x: x + 1.0)
    future = Future()
    program = _Compiled(jitted, future)
    assert not ready(program)
    future.set_result(jitted.lower(jnp.zeros(2)).compile())
    assert ready(program)
    np.testing.assert_array_equal(program(jnp.zeros(2)), 1.0)
    assert jitted._cache_size() == 0  # the compiled program ran, jit compiled nothing
    failing = Future()
    failing.set_exception(RuntimeError("out of memory while compiling"))
    with pytest.raises(RuntimeError, match="out of memory while compiling"):  # a failed compile surfaces at the call
        _Compiled(jitted, failing)(jnp.zeros(2))


class Lifetime:
    """Reward 1 a step; the episode terminates after a lifetime L in 1..9 drawn at reset (obs[1])."""

    observation_size = 2
    action_size = 1

    def reset(self, rng):
        from envs.core import EnvState

        life = jax.random.randint(rng, (), 1, 10).astype(jnp.float32)
        return EnvState(jnp.zeros(()), jnp.stack([jnp.zeros(()), life]), jnp.zeros(()), jnp.zeros(()))

    def step(self, state, action):
        t = state.pipeline_state + 1
        return state.replace(pipeline_state=t, obs=jnp.stack([t, state.obs[1]]), reward=jnp.ones(()),
                             done=(t >= state.obs[1]).astype(jnp.float32))


def eval_lifetimes(key, n, auto_reset=True):
    """The lifetimes evaluation's envs draw: env j resets from fold_in(key, j) (for an auto-reset env, the first
    half of its split, the second being the env's auto-reset key), as `make_trainer`'s evaluate documents."""
    keys = [jax.random.fold_in(key, j) for j in range(n)]
    keys = [jax.random.split(k)[0] for k in keys] if auto_reset else keys
    return np.array([float(Lifetime().reset(k).obs[1]) for k in keys])


def test_evaluation_statistics_are_those_of_each_envs_first_episode():
    n, limit = 64, 6  # lifetimes above 6 end at the time limit instead
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(Lifetime(), episode_length=limit), n))
    agent = make_tqc(SMALL, Lifetime.observation_size, Lifetime.action_size)
    cfg = TrainConfig(num_envs=n, batch_size=8, buffer_capacity=1000, warmup_steps=0, learning_starts=0)
    trainer = make_trainer(env, env, agent, cfg, eval_episode_length=limit)
    state = trainer.init(jax.random.key(0))
    key = jax.random.key(5)
    expected = np.minimum(eval_lifetimes(key, n), limit)  # return = length = min(L, limit)
    assert expected.min() < limit and (expected == limit).any()
    out = jax.device_get(trainer.evaluate(state.agent, state.obs_stats, key))
    assert float(out["eval_return_mean"]) == pytest.approx(expected.mean())
    assert float(out["eval_return_std"]) == pytest.approx(expected.std(), rel=1e-5)
    assert (float(out["eval_return_min"]), float(out["eval_return_max"])) == (expected.min(), expected.max())
    assert float(out["eval_length_mean"]) == pytest.approx(expected.mean())
    assert float(out["eval_length_std"]) == pytest.approx(expected.std(), rel=1e-5)
    assert (float(out["eval_length_min"]), float(out["eval_length_max"])) == (expected.min(), expected.max())


class LongLived(Lifetime):
    """Lifetime without an auto-reset: stepping on past the end gives NaN rewards, and every step is counted."""

    calls = 0

    def step(self, state, action):
        jax.debug.callback(lambda: setattr(LongLived, "calls", LongLived.calls + 1))
        state = super().step(state, action)
        return state.replace(reward=jnp.where(state.pipeline_state > state.obs[1], jnp.nan, 1.0))


@pytest.mark.parametrize("early_exit", [True, False])
def test_evaluation_stops_early_and_ignores_what_follows_each_first_episode(early_exit):
    n = 8
    env = VmapWrapper(EpisodeWrapper(LongLived(), episode_length=1000), n)  # lifetimes 1..9, limit 1000
    agent = make_tqc(SMALL, Lifetime.observation_size, Lifetime.action_size)
    cfg = TrainConfig(num_envs=n, batch_size=8, buffer_capacity=1000, warmup_steps=0, learning_starts=0)
    trainer = make_trainer(env, env, agent, cfg, eval_episode_length=1000, eval_early_exit=early_exit)
    state = trainer.init(jax.random.key(0))
    key = jax.random.key(6)
    expected = eval_lifetimes(key, n, auto_reset=False)
    LongLived.calls = 0
    out = jax.device_get(trainer.evaluate(state.agent, state.obs_stats, key))
    jax.effects_barrier()
    assert np.isfinite(float(out["eval_return_mean"]))  # the NaN rewards after each first episode are masked
    assert float(out["eval_return_mean"]) == pytest.approx(expected.mean())
    assert float(out["eval_length_mean"]) == pytest.approx(expected.mean())
    # the callback runs once per vector step (vmap batches it)
    assert LongLived.calls == (50 if early_exit else 1000)  # one chunk of 50: every lifetime ends by step 9

def test_warmup_actions_are_uniform_in_bounds():
    cfg, trainer = scripted_trainer(unroll_length=50, updates_per_step=0.02)
    state, _ = trainer.iteration(trainer.init(jax.random.key(2)))
    actions = np.asarray(buffer.view(state.buffer).action)[: cfg.env_steps_per_iteration, 0]
    assert actions.min() >= -1 and actions.max() <= 1
    counts = np.histogram(actions, bins=4, range=(-1, 1))[0]
    assert counts.min() > 30  # 200 draws, ~50 a bin


@pytest.mark.parametrize("field,value", [("num_envs", 0), ("batch_size", -1), ("updates_per_step", 0.0),
                                         ("reward_scale", float("nan")), ("normalize_obs", 1),
                                         ("seed", 2**32), ("total_env_steps", 2**31)])
def test_bad_train_config(field, value):
    with pytest.raises(ValueError, match=f"{field}={value!r} is invalid"):
        TrainConfig(**{field: value})


def test_scan_unroll_auto_unrolls_the_update_scan_only_off_the_cpu(monkeypatch):
    """auto: 1 on the CPU backend (this suite's), 4 on a GPU/TPU backend, where unrolling was measured faster;
    an integer is kept as given, in both loops' settings; another word is refused by name."""
    from tqc_jax import host_loop, train

    assert TrainConfig().scan_unroll == host_loop.HostConfig().scan_unroll == 1
    assert TrainConfig(scan_unroll=4).scan_unroll == host_loop.HostConfig(scan_unroll=2).scan_unroll + 2
    monkeypatch.setattr(train.jax, "default_backend", lambda: "gpu")
    assert TrainConfig().scan_unroll == host_loop.HostConfig().scan_unroll == train.AUTO_SCAN_UNROLL == 4
    assert TrainConfig(scan_unroll=1).scan_unroll == 1
    for make in (TrainConfig, host_loop.HostConfig):
        with pytest.raises(ValueError, match="scan_unroll='fast' is invalid: must be auto or an integer >= 1"):
            make(scan_unroll="fast")
        with pytest.raises(ValueError, match="scan_unroll=0 is invalid: must be an integer >= 1"):
            make(scan_unroll=0)


def test_settings_held_in_or_compared_with_int32_counters_are_refused_from_2_31():
    """A learning_starts past the run (a collect-only run) is allowed, up to the int32 env-step counter."""
    TrainConfig(learning_starts=2**31 - 1, warmup_steps=2**31 - 1)
    for field in ("learning_starts", "warmup_steps", "buffer_capacity"):
        with pytest.raises(ValueError, match=rf"{field}=2147483648 is invalid: must be an integer in \[\d, 2147483648\)"):
            TrainConfig(**{field: 2**31})


def test_a_budget_whose_whole_iterations_reach_2_31_is_refused():
    """The loop runs whole iterations, so the budget rounds up; the int32 env-step counter must hold that."""
    TrainConfig(total_env_steps=2**31 - 1024, num_envs=1024, buffer_capacity=1024)
    with pytest.raises(ValueError, match=r"total_env_steps=2147483647 is invalid: rounded up to whole iterations"):
        TrainConfig(total_env_steps=2**31 - 1, num_envs=1024, buffer_capacity=1024)


def test_buffer_sizes_that_no_iteration_or_batch_fits_are_refused():
    """The ring must hold one iteration's num_envs x unroll_length transitions and one batch."""
    TrainConfig(num_envs=8, unroll_length=4, buffer_capacity=32, batch_size=32)  # exactly fits
    with pytest.raises(ValueError, match=r"buffer_capacity=31 is invalid: must be >= num_envs x unroll_length = 32"):
        TrainConfig(num_envs=8, unroll_length=4, buffer_capacity=31, batch_size=16)
    with pytest.raises(ValueError, match=r"batch_size=33 is invalid: must be <= buffer_capacity=32"):
        TrainConfig(num_envs=8, unroll_length=4, buffer_capacity=32, batch_size=33)


def test_too_few_updates_per_iteration_is_refused():
    with pytest.raises(ValueError, match="updates per iteration"):
        TrainConfig(updates_per_step=0.1, unroll_length=2)


def test_running_stats_match_numpy():
    from tqc_jax.train import RunningStats

    x = np.random.default_rng(0).normal(3.0, 2.0, size=(300, 4))
    stats = RunningStats.create(4)
    for chunk in np.split(x, 3):
        stats = stats.update(jnp.asarray(chunk))
    np.testing.assert_allclose(stats.mean, x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.var, x.var(0), rtol=1e-4)


def test_short_pendulum_run_beats_random():
    cfg = TrainConfig(num_envs=16, unroll_length=4, updates_per_step=4.0, batch_size=128, buffer_capacity=50_000,
                      warmup_steps=2000, learning_starts=2000, seed=0)
    env, eval_env = envs.make("pendulum", 16, episode_length=200), envs.make("pendulum", 16, episode_length=200)
    agent = make_tqc(TQCConfig(n_critics=2, n_quantiles=25, critic_hidden=(64, 64), actor_hidden=(64, 64),
                               actor_lr=1e-3, critic_lr=1e-3), 3, 1)
    trainer = make_trainer(env, eval_env, agent, cfg, eval_episode_length=200)
    state = trainer.init(jax.random.key(cfg.seed))
    before = float(trainer.evaluate(state.agent, state.obs_stats, jax.random.key(9))["eval_return_mean"])
    # 14,336 env steps (224 iterations): seeds 0-4 all evaluated at about -148 there (measured at scan_unroll 4, the
    # CPU's default before auto; the test passes at 1); from about 17k to 24k (the budget before) a learned swing-up
    # can collapse for a while (seed 2: -875 at 22.5k, -640 at 23.5k)
    for _ in range(14_336 // cfg.env_steps_per_iteration):
        state, _ = trainer.iteration(state)
    after = float(trainer.evaluate(state.agent, state.obs_stats, jax.random.key(9))["eval_return_mean"])
    assert before < -900  # a random policy: about -1150 on these starts
    assert after > -600, (before, after)


def test_resume_from_checkpoint_equals_uninterrupted(tmp_path):
    from tqc_jax import checkpoint

    _, trainer = scripted_trainer(learning_starts=20)
    state = trainer.init(jax.random.key(3))
    for _ in range(3):
        state, _ = trainer.iteration(state)
    path = checkpoint.save(tmp_path / "checkpoints", 3, state)
    assert checkpoint.latest(tmp_path / "checkpoints") == (3, path)
    resumed = checkpoint.restore(path, trainer.init(jax.random.key(99)))  # template: any fresh state
    for _ in range(3):
        state, m1 = trainer.iteration(state)
        resumed, m2 = trainer.iteration(resumed)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(resumed)):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # bitwise
    np.testing.assert_array_equal(m1["critic_loss"], m2["critic_loss"])


class CountingLifetime(Lifetime):
    resets = 0

    def reset(self, rng):
        CountingLifetime.resets += 1
        return super().reset(rng)


@pytest.mark.parametrize("reset", ["fresh", "pool"])
def test_evaluation_of_an_auto_reset_env_compiles_no_reset(reset):
    """Evaluation counts first episodes only: its program holds the one initial reset, not the auto-reset's."""
    n, limit = 16, 6
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(CountingLifetime(), episode_length=limit), n), reset=reset)
    agent = make_tqc(SMALL, Lifetime.observation_size, Lifetime.action_size)
    cfg = TrainConfig(num_envs=n, batch_size=8, buffer_capacity=1000, warmup_steps=0, learning_starts=0)
    trainer = make_trainer(env, env, agent, cfg, eval_episode_length=limit)
    state = trainer.init(jax.random.key(0))
    key = jax.random.key(7)
    expected = np.minimum(eval_lifetimes(key, n), limit)  # each env's first episode
    CountingLifetime.resets = 0
    out = jax.device_get(trainer.evaluate(state.agent, state.obs_stats, key))
    assert CountingLifetime.resets == 1  # traced once: the initial reset (the auto-reset's step would add one)
    assert float(out["eval_return_mean"]) == pytest.approx(expected.mean())
    assert (float(out["eval_return_min"]), float(out["eval_return_max"])) == (expected.min(), expected.max())


class NaNAtStep3(Lifetime):
    """Lifetime's episodes, whose observation (or, with `reward=True`, reward) is NaN at step 3; episodes of
    lifetime 1 or 2 end before it, on every later episode step the values are finite again."""

    def __init__(self, reward: bool = False):
        self.reward = reward

    def step(self, state, action):
        state = super().step(state, action)
        nan = state.pipeline_state == 3
        if self.reward:
            return state.replace(reward=jnp.where(nan, jnp.nan, state.reward))
        return state.replace(obs=jnp.where(nan, jnp.nan, state.obs))


@pytest.mark.parametrize("reward", [False, True])
@pytest.mark.parametrize("early_exit", [True, False])
def test_evaluation_counts_the_eval_envs_whose_first_episode_went_non_finite(reward, early_exit):
    """`eval_nonfinite_envs`: the eval envs whose first episode gave a NaN observation or reward (those of
    lifetime >= 3 here); an env whose episode ended before step 3 is not counted, nor one whose NaN comes in a
    later episode (the training env, which auto-resets, is never stepped)."""
    n, limit = 32, 6
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(Lifetime(), episode_length=limit), n))
    bad_env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(NaNAtStep3(reward), episode_length=limit), n))
    agent = make_tqc(SMALL, Lifetime.observation_size, Lifetime.action_size)
    cfg = TrainConfig(num_envs=n, batch_size=8, buffer_capacity=1000, warmup_steps=0, learning_starts=0)
    key = jax.random.key(5)
    lifetimes = eval_lifetimes(key, n)
    assert 0 < (lifetimes >= 3).sum() < n
    for eval_env, expected in ((env, 0), (bad_env, int((lifetimes >= 3).sum()))):
        trainer = make_trainer(env, eval_env, agent, cfg, eval_episode_length=limit, eval_early_exit=early_exit)
        state = trainer.init(jax.random.key(0))
        out = jax.device_get(trainer.evaluate(state.agent, state.obs_stats, key))
        assert int(out["eval_nonfinite_envs"]) == expected


class NaNAfter60(Lifetime):
    """Episodes of 1,000 steps whose observation and reward are NaN from step 61 on."""

    def reset(self, rng):
        state = super().reset(rng)
        return state.replace(obs=state.obs.at[1].set(1000.0))

    def step(self, state, action):
        state = super().step(state, action)
        nan = state.pipeline_state > 60
        return state.replace(obs=jnp.where(nan, jnp.nan, state.obs), reward=jnp.where(nan, jnp.nan, state.reward))


@pytest.mark.parametrize("early_exit", [True, False])
def test_the_non_finite_count_ignores_steps_past_the_evaluation_length(early_exit):
    """Early exit steps in chunks of 50, so an evaluation of 60 steps steps to 100: the NaN from step 61 is past its
    length and not counted; an evaluation of 61 steps counts every env."""
    n = 4
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(NaNAfter60(), episode_length=1000), n))
    agent = make_tqc(SMALL, Lifetime.observation_size, Lifetime.action_size)
    cfg = TrainConfig(num_envs=n, batch_size=8, buffer_capacity=1000, warmup_steps=0, learning_starts=0)
    for length, expected in ((60, 0), (61, n)):
        trainer = make_trainer(env, env, agent, cfg, eval_episode_length=length, eval_early_exit=early_exit)
        state = trainer.init(jax.random.key(0))
        out = jax.device_get(trainer.evaluate(state.agent, state.obs_stats, jax.random.key(1)))
        assert int(out["eval_nonfinite_envs"]) == expected
        assert float(out["eval_length_mean"]) == length


def test_a_non_finite_evaluation_is_refused_by_name_and_its_count_pools_over_shards():
    from tqc_jax.run import NonFiniteError, check_evaluation
    from tqc_jax.train import combine_eval_stats

    part = dict(eval_return_mean=1.0, eval_return_std=0.0, eval_return_min=1.0, eval_return_max=1.0,
                eval_length_mean=2.0, eval_length_std=0.0, eval_length_min=2.0, eval_length_max=2.0)
    assert combine_eval_stats([dict(part, eval_nonfinite_envs=0.0), dict(part, eval_nonfinite_envs=3.0),
                               dict(part, eval_nonfinite_envs=1.0)])["eval_nonfinite_envs"] == 4.0
    assert "eval_nonfinite_envs" not in combine_eval_stats([part, part])
    assert check_evaluation(dict(part, eval_nonfinite_envs=0.0), 64) == part
    with pytest.raises(NonFiniteError, match=r"^non-finite observation or reward in the evaluation at env step 1,024: "
                                             r"4 of the eval envs gave one in their reset or first episode$"):
        check_evaluation(dict(part, eval_nonfinite_envs=4.0), 1024)


def _reference_n_step(one_step: dict, num_envs: int, n: int, gamma: float) -> dict:
    """NumPy n-step transitions from the one-step ones (rows in vector-step order, env-minor), per env: the
    discounted rewards of up to n steps of one episode, the last counted step's next obs, and γ^(k−1) times
    its not-terminated, k steps counted; an episode ends where the env's next obs is not its next row's obs."""
    T = len(one_step["reward"]) // num_envs
    per_env = {k: v.reshape((T, num_envs) + v.shape[1:]) for k, v in one_step.items()}
    out = {k: [] for k in per_env}
    for t in range(n - 1, T - 1):  # the stored row of vector step t starts at t − (n − 1); the last step's end is unknown
        s = t - (n - 1)
        for e in range(num_envs):
            reward = 0.0
            for i in range(n):
                u = s + i
                reward += gamma**i * per_env["reward"][u, e]
                ended = not np.array_equal(per_env["obs"][u + 1, e], per_env["next_obs"][u, e])
                if ended or i == n - 1:
                    break
            out["obs"].append(per_env["obs"][s, e])
            out["action"].append(per_env["action"][s, e])
            out["reward"].append(reward)
            out["next_obs"].append(per_env["next_obs"][u, e])
            out["discount"].append(gamma**i * per_env["discount"][u, e])
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("n", [2, 3])
def test_n_step_transitions_match_a_numpy_reference_across_terminations_and_time_limits(n):
    """With n_step = n the buffer holds, from the run's n-th vector step on, the n-step transition of each env
    starting n − 1 steps earlier (its rows: a NumPy re-derivation from the same run's one-step transitions),
    which stops at terminations (no bootstrap) and time limits (bootstrap from the final obs); the first
    n − 1 vector steps store nothing, so each start is stored once and the normaliser counts each obs once.
    Same seed and random actions: same trajectories."""
    gamma = 0.9
    small = TQCConfig(n_critics=2, n_quantiles=10, critic_hidden=(32, 32), actor_hidden=(32, 32), gamma=gamma)

    def collect(n_step):
        kw = dict(num_envs=4, unroll_length=5, updates_per_step=0.2, batch_size=8, buffer_capacity=1000,
                  warmup_steps=10_000, learning_starts=0, normalize_obs=False, n_step=n_step)
        cfg = TrainConfig(**kw)
        env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(Scripted(), episode_length=3), cfg.num_envs))
        trainer = make_trainer(env, env, make_tqc(small, Scripted.observation_size, Scripted.action_size), cfg,
                               eval_episode_length=3)
        state = trainer.init(jax.random.key(3))
        for _ in range(6):
            state, _ = trainer.iteration(state)
        size = int(state.buffer.size)
        assert float(state.obs_stats.count) == size  # the normaliser saw the stored starts, each once
        return {k: np.asarray(getattr(buffer.view(state.buffer), k))[:size]
                for k in ("obs", "action", "reward", "discount", "next_obs")}

    one, multi = collect(1), collect(n)
    num_envs, steps = 4, 6 * 5
    assert len(one["reward"]) == steps * num_envs
    assert len(multi["reward"]) == (steps - (n - 1)) * num_envs  # every start but the last n − 1 steps', once
    ref = _reference_n_step(one, num_envs, n, gamma)
    rows = slice(0, len(ref["reward"]))
    for k, v in ref.items():
        np.testing.assert_allclose(multi[k][rows], v.reshape(multi[k][rows].shape), rtol=1e-5, err_msg=k)
    # the run covers every case: sums cut by a termination (discount 0), cut short by a time limit (bootstrapped
    # after k < n steps: γ^(k−1) > γ^(n−1)) and full n-step ones (γ^(n−1))
    d = ref["discount"]
    assert (d == 0).any() and np.isclose(d, gamma ** (n - 1)).any() and (d > gamma ** (n - 1) + 1e-6).any()


def test_n_step_learning_waits_for_its_first_stored_rows():
    """learning_starts=0 with n_step=3 and one vector step an iteration: the first two iterations store
    nothing (the window fills), so they must not learn from the empty buffer (its samples are NaN); the third
    stores its first rows and learns, and the learner stays finite."""
    cfg, trainer = scripted_trainer(n_step=3, unroll_length=1, updates_per_step=1, learning_starts=0)
    state = trainer.init(jax.random.key(0))
    learning, sizes = [], []
    for _ in range(4):
        state, metrics = trainer.iteration(state)
        learning.append(bool(metrics["learning"]))
        sizes.append(int(state.buffer.size))
    assert sizes == [0, 0, 4, 8] and learning == [False, False, True, True]
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state.agent.critic_params))
    assert int(state.agent.step) == 2 * cfg.updates_per_iteration


def test_learning_starts_null_is_refused_on_device_naming_the_host_loop():
    with pytest.raises(ValueError, match=r"learning_starts=null is invalid on device: .* is the host loop's"):
        TrainConfig(learning_starts=None)


def test_n_step_is_checked():
    with pytest.raises(ValueError, match="n_step=0 is invalid"):
        TrainConfig(n_step=0)
    with pytest.raises(ValueError, match="n_step=2.5 is invalid"):
        TrainConfig(n_step=2.5)


def test_split_iteration_is_the_same_computation_as_the_one_program():
    """split_iteration=True: env steps and updates as two programs, compiled in two threads through
    compile_concurrently, give the one program's states and metrics before and after learning starts."""
    from tqc_jax.train import SplitIteration

    _, fused = scripted_trainer(learning_starts=20)
    _, split = scripted_trainer(learning_starts=20, split_iteration=True)
    assert isinstance(split.iteration, SplitIteration) and not isinstance(fused.iteration, SplitIteration)
    compiled = compile_concurrently(split, jax.random.key(3))
    assert isinstance(compiled.iteration.compiled, SplitIteration)  # the two compiled halves
    a, b, c = fused.init(jax.random.key(3)), split.init(jax.random.key(3)), compiled.init(jax.random.key(3))
    for _ in range(4):  # 20 env steps per iteration: learning starts at the second
        a, metrics_a = fused.iteration(a)
        b, metrics_b = split.iteration(b)
        c, metrics_c = compiled.iteration(c)
        assert sorted(metrics_a) == sorted(metrics_b) == sorted(metrics_c)
        assert tree_equal((b, metrics_b), (a, metrics_a))  # bitwise on the CPU
        assert tree_equal((c, metrics_c), (b, metrics_b))  # ahead-of-time compiled halves = the jitted halves
    assert bool(metrics_a["learning"]) and int(a.agent.step) > 0
    assert split.iteration.collect._cache_size() == split.iteration.learn._cache_size() == 1  # traced once each
    assert compiled.iteration.jitted is split.iteration and split.iteration._cache_size() == 1
    with pytest.raises(ValueError, match="split_iteration=1 is invalid: must be True or False"):
        TrainConfig(split_iteration=1)
