"""Environment layer: the wrappers keep the true final obs and separate truncation from termination."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.core import EnvState
from envs.pendulum import Pendulum
from envs.wrappers import AutoResetWrapper, EpisodeWrapper, VmapWrapper


class Scripted:
    """obs = [step count, reset id]; terminates when the action asks for it (action[0] > 0.5)."""

    observation_size = 2
    action_size = 1

    def reset(self, rng):
        reset_id = jax.random.uniform(rng, (), minval=100.0, maxval=200.0)
        return EnvState(jnp.zeros(()), jnp.stack([jnp.zeros(()), reset_id]), jnp.zeros(()), jnp.zeros(()))

    def step(self, state, action):
        t = state.pipeline_state + 1
        obs = jnp.stack([t, state.obs[1]])
        return state.replace(pipeline_state=t, obs=obs, reward=t, done=(action[0] > 0.5).astype(jnp.float32))


def scripted(num_envs=3, episode_length=4):
    return AutoResetWrapper(VmapWrapper(EpisodeWrapper(Scripted(), episode_length), num_envs))


def test_truncation_keeps_final_obs_and_bootstraps():
    env = scripted(num_envs=2, episode_length=3)
    state = env.reset(jax.random.key(0))
    first_ids = np.asarray(state.obs[:, 1])
    step = jax.jit(env.step)
    for t in (1, 2):
        state = step(state, jnp.zeros((2, 1)))
        np.testing.assert_array_equal(state.done, [0, 0])
        np.testing.assert_array_equal(state.info["final_obs"][:, 0], [t, t])
    state = step(state, jnp.zeros((2, 1)))  # third step: the time limit
    np.testing.assert_array_equal(state.done, [1, 1])
    np.testing.assert_array_equal(state.info["truncation"], [1, 1])
    np.testing.assert_array_equal(state.info["final_obs"][:, 0], [3, 3])  # the true last obs, not the reset one
    np.testing.assert_array_equal(state.info["final_obs"][:, 1], first_ids)
    np.testing.assert_array_equal(state.obs[:, 0], [0, 0])  # the policy sees a fresh episode next
    assert not np.isin(np.asarray(state.obs[:, 1]), first_ids).any()  # drawn afresh, not a cached start
    np.testing.assert_array_equal(state.reward, [3, 3])  # the reward of the transition just taken
    state = step(state, jnp.zeros((2, 1)))
    np.testing.assert_array_equal(state.info["steps"], [1, 1])
    np.testing.assert_array_equal(state.done, [0, 0])


def test_termination_is_not_truncation():
    env = scripted(num_envs=2, episode_length=10)
    state = env.reset(jax.random.key(1))
    state = env.step(state, jnp.array([[0.0], [1.0]]))  # env 1 terminates at its first step
    np.testing.assert_array_equal(state.done, [0, 1])
    np.testing.assert_array_equal(state.info["truncation"], [0, 0])
    discount = 1.0 - state.done * (1.0 - state.info["truncation"])  # what the trainer stores
    np.testing.assert_array_equal(discount, [1, 0])
    np.testing.assert_array_equal(state.info["final_obs"][:, 0], [1, 1])
    np.testing.assert_array_equal(state.obs[:, 0], [1, 0])  # env 1 restarted


def test_termination_at_the_time_limit_is_termination():
    env = scripted(num_envs=1, episode_length=2)
    state = env.reset(jax.random.key(2))
    state = env.step(state, jnp.zeros((1, 1)))
    state = env.step(state, jnp.ones((1, 1)))  # terminates exactly at the limit: no bootstrap
    np.testing.assert_array_equal(state.done, [1])
    np.testing.assert_array_equal(state.info["truncation"], [0])


class Blip(Scripted):
    """Terminates at its third simulator step only: the flag is not sticky, as Brax hopper's `1 - is_healthy`."""

    def step(self, state, action):
        state = super().step(state, action)
        return state.replace(done=(state.pipeline_state == 3).astype(jnp.float32))


def test_action_repeat_ends_the_agent_step_at_a_termination_in_an_early_sub_step():
    """action_repeat=2 over an env that terminates at simulator step 3 only: the agent's second step ends there,
    with the obs and the rewards up to it (Brax's wrapper reads done from the last sub-step, 4, and loses it)."""
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(Blip(), 100, action_repeat=2), 1))
    state = jax.jit(env.reset)(jax.random.key(0))
    step = jax.jit(env.step)
    state = step(state, jnp.zeros((1, 1)))
    np.testing.assert_array_equal(state.done, [0])
    np.testing.assert_array_equal(state.reward, [1 + 2])
    state = step(state, jnp.zeros((1, 1)))
    np.testing.assert_array_equal(state.done, [1])
    np.testing.assert_array_equal(state.info["truncation"], [0])
    np.testing.assert_array_equal(state.info["final_obs"][:, 0], [3])  # the obs at the termination, not step 4's
    np.testing.assert_array_equal(state.reward, [3])  # sub-step 4 came after the end: no reward
    np.testing.assert_array_equal(state.obs[:, 0], [0])  # restarted


@pytest.mark.parametrize("episode_length, action_repeat", [(5, 2), (6, 3), (4, 1)])
def test_episode_length_counts_simulator_steps_as_brax_does(episode_length, action_repeat):
    """As Brax's EpisodeWrapper: episode_length is in simulator steps, each agent step `action_repeat` of them, so
    an episode lasts ceil(episode_length / action_repeat) agent steps; re-derived by stepping by hand."""
    env = scripted(num_envs=1, episode_length=episode_length) if action_repeat == 1 else AutoResetWrapper(
        VmapWrapper(EpisodeWrapper(Scripted(), episode_length, action_repeat), 1))
    sim, agent, ended = 0, 0, None
    while ended is None:  # by hand: agent steps until the simulator steps reach the limit
        sim, agent = sim + action_repeat, agent + 1
        ended = agent if sim >= episode_length else None
    assert env.agent_steps == ended
    state = env.reset(jax.random.key(0))
    for t in range(1, ended + 1):
        state = env.step(state, jnp.zeros((1, 1)))
        np.testing.assert_array_equal(state.info["truncation"], [float(t == ended)])
    np.testing.assert_array_equal(state.info["final_obs"][:, 0], [ended * action_repeat])


def test_pendulum_matches_gymnasium_formulas():
    env = Pendulum()
    state = env.reset(jax.random.key(3))
    theta, speed = map(float, state.pipeline_state)
    for u in (1.0, -0.5, 0.3):
        state = env.step(state, jnp.array([u]))
        torque = 2.0 * u
        angle = (theta + np.pi) % (2 * np.pi) - np.pi
        reward = -(angle**2 + 0.1 * speed**2 + 0.001 * torque**2)
        speed = np.clip(speed + (3 * 10 / 2 * np.sin(theta) + 3.0 * torque) * 0.05, -8, 8)
        theta = theta + speed * 0.05
        np.testing.assert_allclose(float(state.reward), reward, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(state.obs), [np.cos(theta), np.sin(theta), speed], rtol=1e-5, atol=1e-6)


def test_make_pendulum_batched_and_jits_once():
    env = envs.make("pendulum", num_envs=16, episode_length=200)
    assert (env.observation_size, env.action_size) == (3, 1)
    state = env.reset(jax.random.key(0))
    assert state.obs.shape == (16, 3)
    step = jax.jit(env.step)
    for _ in range(3):
        state = step(state, jnp.zeros((16, 1)))
    assert step._cache_size() == 1


def test_unknown_env_lists_valid_names():
    with pytest.raises(ValueError, match=r"env='antt' is unknown: valid names are .*ant.*pendulum"):
        envs.make("antt", 2)


def test_bad_wrapper_settings():
    with pytest.raises(ValueError, match="episode_length=0"):
        envs.make("pendulum", 2, episode_length=0)
    with pytest.raises(ValueError, match="num_envs=0"):
        envs.make("pendulum", 0)
    with pytest.raises(ValueError, match="env.backend='physx'"):
        envs.make("ant", 2, backend="physx")
    with pytest.raises(ValueError, match="env.backend='mjx' is invalid for env=pendulum: it is pure JAX"):
        envs.make("pendulum", 2, backend="mjx")  # not silently ignored


def test_wrapper_settings_are_refused_before_the_simulator_is_built_and_numpy_integers_are_taken(monkeypatch):
    built = []
    real = envs.make_single
    monkeypatch.setattr(envs, "make_single", lambda *a, **k: built.append(a) or real(*a, **k))
    for kwargs, message in ((dict(num_envs=0), "num_envs=0 is invalid"), (dict(num_envs=True), "num_envs=True"),
                            (dict(num_envs=2, episode_length=2.5), "episode_length=2.5 is invalid"),
                            (dict(num_envs=2, action_repeat=0), "action_repeat=0 is invalid"),
                            (dict(num_envs=2, reset="cached"), "env.reset='cached' is invalid")):
        with pytest.raises(ValueError, match=message):
            envs.make("humanoid", **kwargs)
    assert built == []
    env = envs.make("pendulum", np.int64(4), episode_length=np.int32(10), action_repeat=np.int64(2))  # np.arange sweeps
    assert (env.num_envs, env.agent_steps) == (4, 5) and type(env.num_envs) is int
    assert jax.jit(env.reset)(jax.random.key(0)).obs.shape == (4, 3)


def _brax_builds_and_steps(name, backend):
    env = envs.make(name, num_envs=2, episode_length=10, backend=backend)
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, jnp.zeros((2, env.action_size)))
    assert state.obs.shape == (2, env.observation_size)
    assert np.isfinite(np.asarray(state.obs)).all() and np.isfinite(np.asarray(state.reward)).all()
    assert state.info["final_obs"].shape == state.obs.shape


def test_a_brax_env_builds_and_steps():
    _brax_builds_and_steps("inverted_pendulum", "positional")


def test_brax_observation_size_comes_from_an_abstract_trace_not_an_eager_reset(monkeypatch):
    env = envs.make("reacher", num_envs=2, backend="positional")
    inner = env.unwrapped
    eager = type(inner).observation_size.fget(inner)  # Brax's own answer: reset run op by op
    traced = []
    original = type(inner).reset
    monkeypatch.setattr(type(inner), "reset",
                        lambda self, rng: traced.append(isinstance(rng, jax.core.Tracer)) or original(self, rng))
    assert env.observation_size == eager == env.reset(jax.random.key(0)).obs.shape[-1]
    assert traced[0] is True  # the size came from jax.eval_shape
    calls = len(traced)
    assert env.observation_size == eager and len(traced) == calls  # and is kept


@pytest.mark.slow
@pytest.mark.parametrize("backend", envs.BRAX_BACKENDS)
@pytest.mark.parametrize("name", envs.BRAX_ENVS)
def test_every_brax_env_and_backend(name, backend):
    only = envs.brax_envs.ONLY_BACKEND.get(name)
    if only is not None and backend != only:
        with pytest.raises(ValueError, match=f"invalid for env={name}: Brax implements it on env.backend={only} only"):
            envs.make(name, num_envs=2, backend=backend)
        return
    _brax_builds_and_steps(name, backend)


class CountingScripted(Scripted):
    """Scripted, counting how often its `reset` is traced (or run): a compiled step that resets traces it."""

    resets = 0

    def reset(self, rng):
        CountingScripted.resets += 1
        return super().reset(rng)


def test_pool_reset_restarts_from_the_initial_draws_and_compiles_no_reset():
    n, length = 8, 3
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(CountingScripted(), length), n), reset="pool")
    state = env.reset(jax.random.key(4))
    pool_ids = np.asarray(state.obs[:, 1])
    assert len(set(pool_ids.tolist())) == n  # n distinct initial draws
    CountingScripted.resets = 0
    step = jax.jit(env.step)
    ids, restarts = pool_ids, []
    for t in range(1, 4 * length + 1):
        state = step(state, jnp.zeros((n, 1)))
        np.testing.assert_array_equal(state.info["final_obs"][:, 1], ids)  # the transition's own episode
        if t % length:
            np.testing.assert_array_equal(state.done, np.zeros(n))
            continue
        np.testing.assert_array_equal(state.done, np.ones(n))
        np.testing.assert_array_equal(state.info["truncation"], np.ones(n))  # still a time limit: bootstrap
        np.testing.assert_array_equal(state.info["final_obs"][:, 0], np.full(n, length))  # the true last obs
        np.testing.assert_array_equal(state.obs[:, 0], np.zeros(n))  # the policy sees a new episode's start
        np.testing.assert_array_equal(state.info["steps"], np.zeros(n))  # the reset's info, from the same draw
        ids = np.asarray(state.obs[:, 1])
        assert np.isin(ids, pool_ids).all()  # a member of the pool, not a new draw
        restarts.append(ids)
    assert CountingScripted.resets == 0  # the compiled step never traced the env's reset
    np.testing.assert_array_equal(state.info["reset_pool"]["obs"][:, 1], pool_ids)  # the pool does not drift
    restarts = np.stack(restarts)  # (4, n)
    assert (restarts != pool_ids).any(axis=1).all()  # members picked at random, not each env's own first draw
    assert len(set(restarts.ravel().tolist())) > n // 2  # and spread over the pool


def test_fresh_reset_compiles_the_envs_reset_into_the_step():
    """The counter above can fail: with fresh resets the same trace does run the env's reset."""
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(CountingScripted(), 3), 2))
    state = env.reset(jax.random.key(4))
    CountingScripted.resets = 0
    jax.jit(env.step).lower(state, jnp.zeros((2, 1)))
    assert CountingScripted.resets == 1


def test_unknown_reset_mode_is_refused():
    with pytest.raises(ValueError, match=r"env.reset='cached' is invalid: must be one of \('fresh', 'pool'\)"):
        AutoResetWrapper(VmapWrapper(EpisodeWrapper(Scripted(), 3), 2), reset="cached")


_TWO_DEVICES = r'''
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax
host, accel = jax.devices()[:2]
jax.config.update("jax_default_device", accel)  # the second CPU device plays the accelerator
'''


def _run_on_two_devices(script: str, timeout: int) -> None:
    """`script` in a fresh process whose two CPU devices stand in for a host (`host`) and an accelerator
    (`accel`, the default device); it must print "ok"."""
    import subprocess
    import sys
    from pathlib import Path

    proc = subprocess.run([sys.executable, "-c", _TWO_DEVICES + script], cwd=Path(__file__).resolve().parents[1],
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]


_BUILD_ON_HOST = r'''
import numpy as np
import envs
from envs import brax_envs

def on(x):
    return {d.id for d in x.devices()}

def arrays(tree):
    return [x for x in jax.tree.leaves(tree) if isinstance(x, jax.Array)]

from brax import envs as brax_registry
seen = []
_get = brax_registry.get_environment
def recording_get(*args, **kwargs):  # where the build's eager ops run
    seen.append(jax.config.jax_default_device)
    return _get(*args, **kwargs)
brax_registry.get_environment = recording_get

def run(where):
    brax_envs.host_device = lambda: where  # None: built where it runs, as on a CPU
    env = envs.make("hopper", 3, episode_length=4, backend="positional")
    assert seen.pop() == (where or accel) and jax.config.jax_default_device == accel
    raw = env
    while hasattr(raw, "env"):
        raw = raw.env
    if where is not None:  # (built in place, Brax commits most arrays to jax.devices()[0]: here the host)
        assert arrays(raw.sys) and all(on(x) == {accel.id} and not x.committed for x in arrays(raw.sys))
        assert on(raw.sys.link.inertia.mass * 2.0) == {accel.id}  # an eager op runs there
        assert on(jax.jit(lambda: raw.sys.link.inertia.mass * 2.0)()) == {accel.id}  # a program closing over it too
    paths = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(raw.sys)[0]]
    return paths, [np.asarray(x) for x in arrays(raw.sys)], env.observation_size

direct, on_host = run(None), run(host)
assert direct[0] == on_host[0] and direct[2] == on_host[2]  # the same System, the same values
assert len(direct[1]) == len(on_host[1]) > 50 and all(np.array_equal(a, b) for a, b in zip(direct[1], on_host[1]))
print("ok")
'''


def test_a_brax_env_built_on_the_host_is_the_same_env_on_the_default_device():
    """On an accelerator a Brax env is built on the CPU (its ~60 eager ops compile there in ms, not as GPU
    kernels) and its arrays moved over. Two CPU devices stand in for host and accelerator: the moved env's
    arrays are on the default device, uncommitted, and hold the same values as those of the env built in
    place; eager ops and programs on them run there."""
    _run_on_two_devices(_BUILD_ON_HOST, timeout=600)


def test_a_brax_env_is_built_in_place_on_a_cpu():
    from envs import brax_envs

    assert jax.default_backend() != "cpu" or brax_envs.host_device() is None


_EVERY_ENV_ON_HOST = r'''
from envs import brax_envs
brax_envs.host_device = lambda: host

def left_behind(obj, path="env", depth=0, seen=None, out=None):
    """Paths of jax arrays reachable from obj (attributes, containers, pytree leaves) that are not on accel."""
    seen, out = (set(), []) if seen is None else (seen, out)
    if id(obj) in seen or depth > 4:
        return out
    seen.add(id(obj))
    if isinstance(obj, jax.Array):
        if {d.id for d in obj.devices()} != {accel.id}:
            out.append(path)
        return out
    items = (enumerate(obj) if isinstance(obj, (list, tuple)) else obj.items() if isinstance(obj, dict)
             else vars(obj).items() if hasattr(obj, "__dict__") and not isinstance(obj, type) else ())
    for k, x in items:
        left_behind(x, f"{path}.{k}", depth + 1, seen, out)
    if hasattr(obj, "__dataclass_fields__"):
        for i, leaf in enumerate(jax.tree.leaves(obj)):
            left_behind(leaf, f"{path}.<leaf {i}>", depth + 1, seen, out)
    return out

bad = {}
for name in brax_envs.BRAX_ENVS:
    for backend in [brax_envs.ONLY_BACKEND.get(name)] if name in brax_envs.ONLY_BACKEND else brax_envs.BRAX_BACKENDS:
        paths = left_behind(brax_envs.make_brax(name, backend))
        if paths:
            bad[(name, backend)] = paths[:5]
assert not bad, bad
print("ok")
'''


@pytest.mark.slow
def test_every_brax_env_built_on_the_host_leaves_no_array_behind():
    """Every Brax env and backend, built on a stand-in host device: no jax array reachable from the env
    (attributes, containers, pytree leaves, 4 levels deep) stays off the default device."""
    _run_on_two_devices(_EVERY_ENV_ON_HOST, timeout=1200)
