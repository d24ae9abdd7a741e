"""The gymnasium host loop: next-step auto-reset handled, TQC+ schedule, warm-up, resume, Pendulum learns."""

import csv
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from envs.gym_envs import GymVectorEnv
from tqc_jax import buffer
from tqc_jax.host_loop import fill_packed
from tqc_jax.run import check_sweep, run

REPO = Path(__file__).resolve().parents[1]


class Scripted(gym.Env):
    """obs = (episode id, t, 0); episodes alternate: even ids terminate at t=3, odd ids run into the
    time limit (TimeLimit at 5 steps). Actions applied are recorded; bounds are asymmetric."""

    applied: list = []

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(np.array([0.0, -2.0], np.float32), np.array([1.0, 3.0], np.float32))
        self.episode, self.t = -1, 0

    def _obs(self):
        return np.array([self.episode, self.t, 0.0], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        Scripted.applied.append(np.array(action))
        self.t += 1
        terminated = self.episode % 2 == 0 and self.t == 3
        return self._obs(), 1.0, terminated, False, {}


gym.register("TqcScripted-v0", entry_point=Scripted, max_episode_steps=5)


class _Episodes(gym.Env):
    """obs = (episode id, t), one action in [-1, 1]; `step` is the subclass's script."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.episode, self.t = -1, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return np.array([self.episode, 0.0], np.float32), {}


class Falls(_Episodes):
    """Reward 1 a step; episode k: k % 3 == 0 falls (terminates at t=3 with reward -100), k % 3 == 1 reaches its
    goal (terminates at t=3 with reward 5), k % 3 == 2 gets -100 at t=2 without ending and runs into the limit (4)."""

    def step(self, action):
        self.t += 1
        kind = self.episode % 3
        terminated = kind in (0, 1) and self.t == 3
        reward = -100.0 if (kind == 0 and terminated) or (kind == 2 and self.t == 2) else (5.0 if terminated else 1.0)
        return np.array([self.episode, self.t], np.float32), reward, terminated, False, {}


gym.register("TqcFalls-v0", entry_point=Falls, max_episode_steps=4)
FALLS_RETURNS = {0: 2 - 100.0, 1: 2 + 5.0, 2: 3 - 100.0}  # the env's own return of each kind of episode


@pytest.mark.parametrize("fall_reward", [None, -10.0])
def test_fall_reward_replaces_only_a_terminating_fall_in_the_stored_reward_never_in_the_returns(fall_reward):
    env = GymVectorEnv("TqcFalls-v0", num_envs=1, fall_reward=fall_reward)
    env.reset(seed=0)
    stored, returns, episode, t = [], [], 0, 0
    for _ in range(3 * 5 + 1):  # three episodes (4, 4 and 5 steps with the auto-reset step each), then one more
        step = env.step(np.zeros((1, 1), np.float32))
        returns += list(step["episode_returns"])
        if not step["valid"][0]:  # the auto-reset step: not a transition
            episode, t = episode + 1, 0
            continue
        t += 1
        stored.append((episode % 3, t, float(step["reward"][0]), bool(step["terminated"][0])))
    fall = -100.0 if fall_reward is None else fall_reward
    assert stored[:9] == [(0, 1, 1.0, False), (0, 2, 1.0, False), (0, 3, fall, True),
                          (1, 1, 1.0, False), (1, 2, 1.0, False), (1, 3, 5.0, True),  # the goal's end kept
                          (2, 1, 1.0, False), (2, 2, -100.0, False), (2, 3, 1.0, False)]  # a -100 that goes on kept
    assert returns[:3] == [FALLS_RETURNS[0], FALLS_RETURNS[1], FALLS_RETURNS[2]]  # the env's own, either way


def test_fall_reward_reaches_a_runs_env_and_its_logged_returns_stay_the_envs(tmp_path, monkeypatch):
    made, real_init = [], GymVectorEnv.__init__

    def init_spy(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        made.append(self.fall_reward)

    monkeypatch.setattr(GymVectorEnv, "__init__", init_spy)
    run_dir = run(_cfg(tmp_path, "falls", "env.id=TqcFalls-v0", "num_envs=1", "env.fall_reward=-10",
                       "total_env_steps=60", "warmup_steps=60", "eval_every=60", "checkpoint_every=60"))
    assert made and set(made) == {-10.0}  # the training env and the eval env (whose returns are the env's too)
    episodes = list(csv.DictReader((run_dir / "episodes.csv").open()))
    assert len(episodes) >= 10
    assert [float(r["return"]) for r in episodes] == [FALLS_RETURNS[k % 3] for k in range(len(episodes))]
    for bad in ("nan", "true", "'x'"):
        with pytest.raises(ValueError, match=rf"env.fall_reward=.* is invalid: must be a finite number, or null"):
            run(_cfg(tmp_path, f"bad_{len(bad)}", "env.id=TqcFalls-v0", f"env.fall_reward={bad}"))


class Counts(_Episodes):
    """Simulator step t of an episode (from 1) gives reward t + 10·action and obs (episode, t); even episodes
    terminate at t=5, odd ones run into the time limit (7). Every applied action is recorded."""

    applied: list = []

    def step(self, action):
        Counts.applied.append(float(action[0]))
        self.t += 1
        terminated = self.episode % 2 == 0 and self.t == 5
        return np.array([self.episode, self.t], np.float32), self.t + 10.0 * float(action[0]), terminated, False, {}


gym.register("TqcCounts-v0", entry_point=Counts, max_episode_steps=7)


def _transitions(env, actions):
    """(obs, action, reward, next obs, terminated, truncated) of every stored step of `actions` (one env)."""
    obs, rows = env.reset(seed=0), []
    for a in actions:
        step = env.step(np.full((1, 1), a, np.float32))
        if step["valid"][0]:
            rows.append((tuple(obs[0]), a, float(step["reward"][0]), tuple(step["next_obs"][0]),
                         bool(step["terminated"][0]), bool(step["truncated"][0]), list(step["episode_lengths"])))
        obs = step["next_obs"]
    return rows


@pytest.mark.parametrize("repeat, vectorization", [(2, "sync"), (3, "sync"), (2, "async")])
def test_action_repeat_holds_each_action_sums_its_rewards_and_ends_at_an_early_sub_step(repeat, vectorization):
    """Against the same env stepped one simulator step at a time, each action given `repeat` times by hand: an agent
    step's reward is the sum of its sub-steps', its next obs the last sub-step's, and an episode that ends in an
    early sub-step (a termination at t=5, the time limit at t=7) ends the agent step there, with its flag."""
    actions = np.round(np.linspace(-1.0, 1.0, 23), 3)
    Counts.applied = []
    env = GymVectorEnv("TqcCounts-v0", num_envs=1, vectorization=vectorization, action_repeat=repeat)
    assert env.action_repeat == repeat and env.time_limit == 7  # the limit stays in simulator steps
    got = _transitions(env, actions)
    applied = list(Counts.applied)  # (sync: this process's env; the reference's below appends too)
    env.close()
    plain = GymVectorEnv("TqcCounts-v0", num_envs=1)
    sim, expected, ended = plain.reset(seed=0), [], False
    for a in actions:  # the reference: simulator steps by hand, grouped
        if ended:  # the agent step after an episode's end is its reset step (the action unused), as in one step
            sim, ended = plain.step(np.full((1, 1), a, np.float32))["next_obs"], False
            continue
        first, total, length = sim, 0.0, 0
        while not ended and length < repeat:
            step = plain.step(np.full((1, 1), a, np.float32))
            total, length, sim = total + float(step["reward"][0]), length + 1, step["next_obs"]
            ended = bool(step["terminated"][0] or step["truncated"][0])
        expected.append((tuple(first[0]), a, total, tuple(sim[0]), bool(step["terminated"][0]),
                         bool(step["truncated"][0])))
    plain.close()
    assert len(got) >= 8 and len(expected) >= len(got)
    drop = lambda rows: [r[:2] + r[3:6] for r in rows]  # noqa: E731  (the reward compared apart: float32 sums)
    assert drop(got) == drop(expected[: len(got)])
    np.testing.assert_allclose([g[2] for g in got], [e[2] for e in expected[: len(got)]], rtol=1e-6)
    steps = -(-5 // repeat), -(-7 // repeat)  # agent steps of a terminated and of a truncated episode
    ends = [(g[4], g[5], g[6]) for g in got if g[4] or g[5]]
    assert ends[:2] == [(True, False, [steps[0]]), (False, True, [steps[1]])]  # lengths counted in agent steps
    if vectorization == "sync":
        held = [r[1] for r in got for _ in range(int(r[3][1] - r[0][1]))]  # an agent step's action, per sub-step
        # each action applied to every sub-step it holds
        assert len(held) > len(got) and applied == pytest.approx(held, abs=1e-6)
    with pytest.raises(ValueError, match=r"env.action_repeat=0 is invalid: must be a positive integer"):
        GymVectorEnv("TqcCounts-v0", num_envs=1, action_repeat=0)


@pytest.mark.parametrize("repeat", [2, 3])
def test_with_action_repeat_fall_reward_replaces_only_the_falling_sub_steps_penalty(repeat):
    """Falls at repeat 2: sub-steps (1, 1) then (-100, terminating), so the fall's agent step is -100 alone; at
    repeat 3 it is 1 + 1 − 100. Only the −100 becomes fall_reward; a goal's end and a −100 that goes on are summed
    as they are, and the returns stay the env's own."""
    env = GymVectorEnv("TqcFalls-v0", num_envs=1, fall_reward=-10.0, action_repeat=repeat)
    env.reset(seed=0)
    stored, returns = [], []
    for _ in range(12):
        step = env.step(np.zeros((1, 1), np.float32))
        returns += list(step["episode_returns"])
        if step["valid"][0]:
            stored.append((float(step["reward"][0]), bool(step["terminated"][0])))
    env.close()
    if repeat == 2:  # falls: (1+1), (fall); goal: (1+1), (5); a -100 on: (1-100), (1+1) into the limit 4
        assert stored[:6] == [(2.0, False), (-10.0, True), (2.0, False), (5.0, True), (-99.0, False), (2.0, False)]
    else:  # falls: (1+1+fall); goal: (1+1+5); a -100 on: (1-100+1), (1) into the limit 4
        assert stored[:4] == [(2.0 - 10.0, True), (7.0, True), (-98.0, False), (1.0, False)]
    assert returns[:3] == [FALLS_RETURNS[0], FALLS_RETURNS[1], FALLS_RETURNS[2]]


def test_action_repeat_reaches_a_runs_envs_and_its_counts_are_agent_steps(tmp_path, monkeypatch):
    """env.action_repeat=2 through `run`: the training and eval envs hold it; episodes.csv's lengths and env steps
    count agent steps (TqcScripted's 3-step terminations take 2, its 5-step limit 3), so env steps end at the
    budget of agent steps; the n-step check reads the limit in agent steps; a config saved before the key existed
    resumes as action_repeat 1 and cannot change it."""
    from omegaconf import OmegaConf

    from tqc_jax.run import check_resume_settings

    made, real_init = [], GymVectorEnv.__init__

    def init_spy(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        made.append(self.action_repeat)

    monkeypatch.setattr(GymVectorEnv, "__init__", init_spy)
    run_dir = run(_cfg(tmp_path, "repeat", "env.action_repeat=2", "num_envs=1", "total_env_steps=40",
                       "warmup_steps=40", "eval_every=40", "checkpoint_every=40"))
    assert made and set(made) == {2}
    episodes = list(csv.DictReader((run_dir / "episodes.csv").open()))
    assert [int(r["length"]) for r in episodes] == [2 if k % 2 == 0 else 3 for k in range(len(episodes))]
    assert [int(r["env_steps"]) for r in episodes] == list(np.cumsum([int(r["length"]) for r in episodes]))
    assert int(list(csv.DictReader((run_dir / "metrics.csv").open()))[-1]["env_steps"]) == 40
    with pytest.raises(ValueError, match=r"n_step=4 is invalid: must be <= the episode's time limit 3 in agent steps"):
        run(_cfg(tmp_path, "n4", "env.action_repeat=2", "n_step=4"))  # 5 simulator steps over 2
    run(_cfg(tmp_path, "n3", "env.action_repeat=2", "n_step=3", "total_env_steps=8", "warmup_steps=8",
             "eval_every=8", "checkpoint_every=8"))  # ceil(5 / 2) agent steps: allowed
    saved = OmegaConf.load(run_dir / "config.yaml")
    del saved.env["action_repeat"]  # the run's config as written before the key existed
    check_resume_settings(saved, _cfg(tmp_path, "repeat"))  # a config composed now says 1: no change
    with pytest.raises(ValueError, match=r"env.action_repeat=2 differs from the run's env.action_repeat=1: the env's "
                                         r"settings define the task"):  # the value it ran with, named
        check_resume_settings(saved, _cfg(tmp_path, "repeat", "env.action_repeat=2"))
    for key, good, bad, allowed in (("env.action_repeat", "2", "0", "a positive integer"),  # a sweep's pre-check
                                    ("env.episode_length", "4", "0", "a positive integer or null"),
                                    ("env.fall_reward", "-10", "nan", "a finite number, or null")):
        with pytest.raises(SystemExit, match=rf"job 1 \(.*{key}={bad}\): {key}={bad} is invalid: must be {allowed}"):
            check_sweep(["-m", "env=gym", "env.id=TqcScripted-v0", f"{key}={good},{bad}"])


@pytest.mark.parametrize("name", ["gym", "bipedal_walker", "bipedal_walker_hardcore", "humanoid_v5", "walker2d_v5",
                                  "halfcheetah_v5", "ant_v5", "hopper_v5", "pendulum_v1"])
def test_every_gymnasium_preset_takes_the_loops_env_options_as_plain_overrides(name):
    """env.action_repeat and env.fall_reward are keys of every gymnasium env group, so the README's plain
    `env.action_repeat=2` composes (Hydra refuses an override of a key a group lacks without `+`)."""
    from hydra import compose, initialize_config_dir

    from envs.gym_envs import GYM_PRESETS

    assert set(GYM_PRESETS) | {"gym"} == {"gym", "bipedal_walker", "bipedal_walker_hardcore", "humanoid_v5",
                                          "walker2d_v5", "halfcheetah_v5", "ant_v5", "hopper_v5", "pendulum_v1"}
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=[f"env={name}", "env.action_repeat=2", "env.fall_reward=-10"])
        default = compose("config", overrides=[f"env={name}"])
    assert (cfg.env.action_repeat, cfg.env.fall_reward) == (2, -10)
    assert (default.env.action_repeat, default.env.fall_reward) == (1, None)


def test_policy_noise_counts_a_fall_and_the_envs_return_with_action_repeat_and_fall_reward(tmp_path):
    """benchmarks/policy_noise.py on a TqcFalls run with env.action_repeat=3 and env.fall_reward=-10: every replayed
    env's first episode falls in its first agent step (1 + 1 − 100 over 3 simulator steps), so it is a fall of
    length 1 whose return is the env's own −98 (not −8 with the −100 replaced, nor a missed fall on the sum)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("policy_noise", REPO / "benchmarks" / "policy_noise.py")
    policy_noise = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(policy_noise)
    run_dir = run(_cfg(tmp_path, "pn", "env.id=TqcFalls-v0", "num_envs=1", "env.fall_reward=-10",
                       "env.action_repeat=3", "total_env_steps=40", "warmup_steps=40", "eval_every=40",
                       "checkpoint_every=40"))
    rows = policy_noise.replay(run_dir, 40, [0.0, 1.0], episodes=2, seed=0)
    # the second scale resets the same envs into their second episode, which reaches its goal (1 + 1 + 5): no fall
    assert [(r["ret"], r["length"], r["fell"]) for r in rows] == [(FALLS_RETURNS[0], 1, 1)] * 2 + [(7.0, 1, 0)] * 2


def test_next_step_auto_reset_is_never_stored_and_termination_is_kept_apart():
    env = GymVectorEnv("TqcScripted-v0", num_envs=2)
    state = buffer.init(1000, (np.zeros(3), np.zeros(2), np.zeros(()), np.zeros(()), np.zeros(3)))
    obs = env.reset(seed=0)
    packed = np.empty((2, 3 + 2 + 2 + 3 + 1), np.float32)
    stored = []
    ended_returns = []
    for _ in range(40):
        action = np.zeros((2, 2), np.float32)
        step = env.step(action)
        fill_packed(packed, obs, action, step, reward_scale=1.0)
        state = buffer.add_rows(state, packed[:, :-1], packed[:, -1] > 0.5)
        stored += [row for row, keep in zip(packed.copy(), step["valid"]) if keep]
        ended_returns += list(step["episode_returns"])
        obs = step["next_obs"]
    rows = np.asarray(buffer.view(state)[0])[: int(state.size)]  # obs leaf; the buffer holds exactly the kept rows
    np.testing.assert_array_equal(rows, np.array(stored)[:, :3])
    stored = np.array(stored)
    o_ep, o_t, d, n_ep, n_t = stored[:, 0], stored[:, 1], stored[:, 6], stored[:, 7], stored[:, 8]
    assert np.all(o_ep == n_ep) and np.all(n_t == o_t + 1)  # no transition links two episodes
    terminal = (o_ep % 2 == 0) & (n_t == 3)
    truncated = (o_ep % 2 == 1) & (n_t == 5)
    assert terminal.sum() >= 6 and truncated.sum() >= 6
    assert np.all(d[terminal] == 0.0) and np.all(d[~terminal] == 1.0)  # truncation bootstraps
    assert np.all(n_t <= 5) and not np.any((o_ep % 2 == 0) & (n_t > 3))  # true final obs kept, nothing after it
    assert sorted(set(ended_returns)) == [3.0, 5.0]  # per-episode returns: 3 steps or 5 steps of reward 1


def test_actions_in_minus_one_one_map_onto_the_box():
    env = GymVectorEnv("TqcScripted-v0", num_envs=1)
    np.testing.assert_allclose(env.scale_action(np.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [5.0, -7.0]])),
                               [[0, -2], [1, 3], [0.5, 0.5], [1, -2]])


def _cfg(tmp_path, name, *extra):
    from hydra import compose, initialize_config_dir

    base = ["env=gym", "env.id=TqcScripted-v0", "num_envs=2", "algo.n_critics=2", "algo.n_quantiles=5",
            "algo.critic_hidden=[16,16]", "algo.actor_hidden=[16,16]", "eval_envs=2", "buffer_capacity=4096",
            f"run_dir={tmp_path / name}", "progress=false"]
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        return compose("config", overrides=base + list(extra))


def _capture_trainer(monkeypatch) -> dict:
    """The HostTrainer the next `run` builds, as built["trainer"] once built."""
    import tqc_jax.host_loop as host_loop

    built = {}
    real = host_loop.make_host_trainer

    def spy(*args, **kwargs):
        built["trainer"] = real(*args, **kwargs)
        return built["trainer"]

    monkeypatch.setattr("tqc_jax.run.make_host_trainer", spy)
    return built


def test_tqc_plus_batch_schedule_compiles_once_per_size_and_warmup_is_uniform(tmp_path, monkeypatch):
    built = _capture_trainer(monkeypatch)
    Scripted.applied = []
    cfg = _cfg(tmp_path, "plus", "algo=tqc_plus", "total_env_steps=400", "warmup_steps=200",
               "batch_size_start=8", "batch_size=32", "batch_growth_updates=300", "batch_size_steps=3", "utd=2.0",
               "eval_every=400", "checkpoint_every=400")
    run_dir = run(cfg)
    trainer = built["trainer"]
    assert trainer.cfg.batch_sizes == (8, 16, 32)
    assert trainer.compiled_batch_sizes() == [8, 16, 32]  # every size used, each compiled once:
    assert all(n == 1 for n in trainer.compiled_programs().values())
    assert trainer.store_programs() == 1  # and the steps before the first batch: one program, no updates
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    # utd 2 from the first stored batch: the step that brings the stored transitions to 8 or 9 (2 envs, a reset
    # step stores 1) and every later one credit 2 updates per stored transition, run 4 (utd x num_envs) a call
    final = int(rows[-1]["env_steps"])
    assert final in (400, 401) and 2 * (final - 8) - 4 < int(rows[-1]["updates"]) <= 2 * (final - 6)
    assert int(rows[-1]["compiled_programs"]) == 3 + 1  # reported: one per size, and the store-only step
    for r in rows:  # updates x batch / stored transitions at the row: utd x the batch size in use
        assert float(r["replay_ratio"]) == 2.0 * int(r["batch_size"])
    assert int(rows[-1]["batch_size"]) == 32  # grown: ~800 updates, 300 of growth
    warm = np.array(Scripted.applied[:200])  # the training env's first 200 actions (eval runs later)
    assert np.all((warm >= [0, -2]) & (warm <= [1, 3]))
    for j, (lo, hi) in enumerate(((0.0, 1.0), (-2.0, 3.0))):  # uniform over the box: each quarter ~ 1/4
        counts = np.histogram(warm[:, j], bins=4, range=(lo, hi))[0] / len(warm)
        assert np.all(np.abs(counts - 0.25) < 0.1), counts
    # the run's policy and evaluation work as for on-device runs, and make no training simulators (num_envs
    # of them, processes where async) and leave none open: only the eval env, closed once used
    from envs import gym_envs
    from tqc_jax import load_policy
    from tqc_jax.evaluate import evaluate

    made, real_close = [], gym_envs.GymVectorEnv.close
    real_init = gym_envs.GymVectorEnv.__init__

    def init_spy(self, env_id, num_envs, *args, **kwargs):
        made.append(dict(num_envs=num_envs, closed=False))
        self._spy = made[-1]
        real_init(self, env_id, num_envs, *args, **kwargs)

    def close_spy(self):
        self._spy["closed"] = True
        real_close(self)

    monkeypatch.setattr(gym_envs.GymVectorEnv, "__init__", init_spy)
    monkeypatch.setattr(gym_envs.GymVectorEnv, "close", close_spy)
    action = np.asarray(load_policy(run_dir)(np.zeros((3, 3), np.float32)))
    assert action.shape == (3, 2) and np.all(np.abs(action) <= 1)
    assert made == []  # the run's policy files: no env at all
    np.testing.assert_array_equal(np.asarray(load_policy(run_dir, step=400)(np.zeros((3, 3), np.float32))), action)
    assert made == [dict(num_envs=1, closed=True)]  # from the checkpoint: one env for the sizes, closed
    result = evaluate(run_dir, episodes=2)
    # each eval env is a new Scripted: its first episode (id 0, even) terminates at t=3 with reward 1 a step
    assert result["checkpoint_step"] == 400 and result["eval_length_mean"] == 3.0 == result["eval_return_mean"]
    assert made[1:] == [dict(num_envs=2, closed=True)]  # episodes=2 eval envs, not the run's 2 training ones


def test_resume_continues_the_episode_count_and_the_metrics(tmp_path, monkeypatch):
    """The newest checkpoint removed, as a run killed hard after writing rows past its last checkpoint
    leaves it: the resume continues from the older one and drops the rows written after it, so the
    episode numbers and the metrics' steps do not repeat."""
    import shutil

    from tqc_jax.checkpoint import latest
    from tqc_jax.run import resume_config

    first = run(_cfg(tmp_path, "r", "total_env_steps=300", "warmup_steps=100", "learning_starts=100",
                     "eval_every=150", "checkpoint_every=150"))
    episodes_before = list(csv.DictReader((first / "episodes.csv").open()))
    newest = latest(first / "checkpoints")
    shutil.rmtree(newest[1])
    resumed_at = latest(first / "checkpoints")[0]
    assert 0 < resumed_at < newest[0] and max(int(r["env_steps"]) for r in episodes_before) > resumed_at

    run(resume_config(first, ["total_env_steps=600"]))
    episodes = list(csv.DictReader((first / "episodes.csv").open()))
    numbers = [int(r["episode"]) for r in episodes]
    assert numbers == list(range(1, len(numbers) + 1)) and len(numbers) > len(episodes_before)
    kept = [r for r in episodes_before if int(r["env_steps"]) <= resumed_at]
    assert episodes[:len(kept)] == kept and int(episodes[len(kept)]["env_steps"]) > resumed_at
    # the scripted env pays 1 a step, its episodes last 3 (terminated) or 5 (time limit) steps: each row's return
    # is its length, and the last-10 mean is that of the file's own returns, across the resume too
    returns = np.array([float(r["return"]) for r in episodes])
    assert set(returns) == {3.0, 5.0} and all(float(r["return"]) == float(r["length"]) for r in episodes)
    assert [r["return_mean_last_10"] for r in episodes[:9]] == [""] * 9  # blank before the 10th episode
    np.testing.assert_allclose([float(r["return_mean_last_10"]) for r in episodes[9:]],
                               [returns[i - 9:i + 1].mean() for i in range(9, len(returns))])
    metrics = list(csv.DictReader((first / "metrics.csv").open()))
    steps = [int(r["env_steps"]) for r in metrics]
    assert steps == sorted(set(steps)) and steps[0] < 300 < steps[-1] and steps[-1] >= 600
    updates = [int(r["updates"]) for r in metrics]
    assert updates == sorted(updates) and updates[-1] > max(u for s, u in zip(steps, updates) if s <= 300) > 0
    assert int(metrics[-1]["episodes"]) == numbers[-1]
    # a refused resume (its checkpoint is past the budget) closes the simulators it had built, train and eval
    closed, real_close = [], GymVectorEnv.close
    monkeypatch.setattr(GymVectorEnv, "close", lambda self: (closed.append(self), real_close(self))[1])
    with pytest.raises(ValueError, match="past total_env_steps=100"):
        run(resume_config(first, ["total_env_steps=100"]))
    assert len(closed) == 2 and closed[0] is not closed[1]


def _random_pendulum_return(episodes=10):
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(0)
    total = []
    for i in range(episodes):
        env.reset(seed=100 + i)
        ret, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(rng.uniform(-2, 2, size=1))
            ret += r
            done = term or trunc
        total.append(ret)
    return float(np.mean(total))


def test_pendulum_v1_learns_through_the_cli(tmp_path):
    run_dir = tmp_path / "pv1"
    cmd = [sys.executable, "-m", "tqc_jax.run", "env=gym", "env.id=Pendulum-v1", "num_envs=4", "utd=1.0",
           "total_env_steps=6000", "warmup_steps=1000", "eval_every=6000", "checkpoint_every=6000", "eval_envs=5",
           "algo.n_critics=2", "algo.n_quantiles=10", "algo.critic_hidden=[64,64]", "algo.actor_hidden=[64,64]",
           "algo.actor_lr=1e-3", "algo.critic_lr=1e-3", "algo.alpha_lr=1e-3", "batch_size=128",
           f"run_dir={run_dir}"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("config.yaml", "metrics.csv", "episodes.csv", "learning_curve.png"):
        assert (run_dir / name).exists(), name
    final = float(list(csv.DictReader((run_dir / "metrics.csv").open()))[-1]["eval_return_mean"])
    # the host loop's progress bar (one line per logging point off a terminal): all steps done, a rate, the
    # eval return the CSV holds, no time left
    bars = re.findall(r"\] +([\d,]+)/([\d,]+) +([\d,]+) steps/s +eval return (-?[\d,.]+) +ETA ([\d,]+) s", proc.stdout)
    assert bars and bars[-1][:2] == ("6,000", "6,000") and int(bars[-1][2].replace(",", "")) > 0, proc.stdout[-2000:]
    assert bars[-1][3:] == (f"{final:,.1f}", "0")
    random = _random_pendulum_return()
    assert final > random + 500, (final, random)  # random ≈ -1200; a learned swing-up is above -700


def test_droq_preset_learns_pendulum_v1_in_a_thousand_env_steps(tmp_path):
    """algo=droq: two TQC critics with dropout and LayerNorm, the actor stepped once per transition
    (policy_delay = utd), here at UTD 10 with 64-wide networks: 1,000 learning env steps (random ≈ −1,200)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        preset = OmegaConf.to_container(compose("config", overrides=["env=bipedal_walker", "algo=droq"]))
        cfg = compose("config", overrides=[
            "algo=droq", "env=gym", "env.id=Pendulum-v1", "num_envs=1", "utd=10", "algo.policy_delay=10",
            "total_env_steps=1200", "warmup_steps=200", "learning_starts=200", "eval_every=1200", "eval_envs=5",
            "checkpoint_every=1200", "algo.critic_hidden=[64,64]", "algo.actor_hidden=[64,64]", "batch_size=128",
            f"run_dir={tmp_path / 'droq'}", "progress=false"])
    algo = preset["algo"]
    assert (algo["n_critics"], algo["critic_dropout"], algo["critic_layer_norm"]) == (2, 0.01, True)
    assert algo["policy_delay"] == preset["utd"] == 20 and preset["warmup_steps"] == 5000
    last = list(csv.DictReader((run(cfg) / "metrics.csv").open()))[-1]
    assert float(last["actor_updated"]) == pytest.approx(0.1)  # one actor step in ten updates
    assert float(last["eval_return_mean"]) > _random_pendulum_return() + 700, last["eval_return_mean"]


def test_d2rl_runs_through_the_cli_config_and_its_policy_loads_as_trained(tmp_path):
    """algo.d2rl=true reaches the agent (the checkpoint's kernels after the first take the input too), the run's
    policy files and its checkpoint rebuild the same dense actor (a plain one would not restore), the NumPy D2RL
    forward pass of the saved parameters is load_policy's action, and a resume cannot switch it off."""
    from tqc_jax import TQCConfig, checkpoint, load_policy, make_tqc
    from tqc_jax.train import RunningStats
    from tqc_jax.run import resume_config

    run_dir = run(_cfg(tmp_path, "d2rl", "algo.d2rl=true", "total_env_steps=200", "warmup_steps=50",
                       "learning_starts=50", "eval_every=200", "checkpoint_every=200"))
    step, path = checkpoint.latest(run_dir / "checkpoints")
    # the critics' second kernels take [h, obs, action] (16 + 3 + 2 rows), per critic
    assert (2, 16 + 3 + 2, 16) in checkpoint.stored_shapes(path).values()
    agent = make_tqc(TQCConfig(n_critics=2, n_quantiles=5, critic_hidden=(16, 16), actor_hidden=(16, 16), d2rl=True), 3, 2)
    import jax

    template = (agent.init(jax.random.key(0)).actor_params, RunningStats.create(3))
    actor = checkpoint.restore(checkpoint.latest(run_dir / "policy")[1], template)[0]["params"]["MLP_0"]
    assert np.asarray(actor["Dense_1"]["kernel"]).shape == (16 + 3, 16)  # [h, obs]: 3 observations
    assert np.asarray(actor["Dense_2"]["kernel"]).shape == (16, 4)  # the head: the last hidden layer alone
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    x = obs.astype(np.float64)  # the scripted env's runs do not normalise (normalize_obs false for gym runs)
    h = np.maximum(x @ np.asarray(actor["Dense_0"]["kernel"], np.float64) + np.asarray(actor["Dense_0"]["bias"]), 0)
    h = np.maximum(np.concatenate([h, x], 1) @ np.asarray(actor["Dense_1"]["kernel"], np.float64)
                   + np.asarray(actor["Dense_1"]["bias"]), 0)
    mean = (h @ np.asarray(actor["Dense_2"]["kernel"], np.float64) + np.asarray(actor["Dense_2"]["bias"]))[:, :2]
    for policy in (load_policy(run_dir), load_policy(run_dir, step=step)):
        np.testing.assert_allclose(np.asarray(policy(obs)), np.tanh(mean), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match=r"algo.d2rl=False differs from the run's algo.d2rl=True"):
        resume_config(run_dir, ["algo.d2rl=false"])


def test_max_episodes_stops_the_run_with_a_final_checkpoint_and_row(tmp_path, capsys):
    from tqc_jax import checkpoint

    run_dir = run(_cfg(tmp_path, "m", "total_env_steps=100000", "max_episodes=5", "warmup_steps=50",
                       "learning_starts=1000", "eval_every=100000", "checkpoint_every=100000"))
    episodes = list(csv.DictReader((run_dir / "episodes.csv").open()))
    assert len(episodes) in (5, 6)  # two envs: both may end an episode in the last step
    last = list(csv.DictReader((run_dir / "metrics.csv").open()))[-1]
    assert int(last["episodes"]) == len(episodes) and last["eval_return_mean"] != "" and float(last["eval_s"]) > 0
    assert checkpoint.latest(run_dir / "checkpoints")[0] == int(last["env_steps"]) < 100
    shares = [float(last[k]) for k in ("env_share", "dispatch_share", "wait_share")]  # where the loop's time went
    assert all(0 < x < 1 for x in shares) and sum(shares) <= 1
    # resumed as it is, the run is complete (its stop rule held): no step, row, checkpoint or policy more
    from tqc_jax.run import resume_config

    files = {p_: p_.read_bytes() for p_ in (run_dir / "metrics.csv", run_dir / "episodes.csv")}
    before = (checkpoint.steps(run_dir / "checkpoints"), checkpoint.steps(run_dir / "policy"))
    events = sorted((run_dir / "tb").iterdir()) if (run_dir / "tb").is_dir() else []
    run(resume_config(run_dir, []))
    assert "resume: the run is complete (it stopped on its stop rule" in capsys.readouterr().out
    assert (sorted((run_dir / "tb").iterdir()) if (run_dir / "tb").is_dir() else []) == events  # no new events file
    assert (checkpoint.steps(run_dir / "checkpoints"), checkpoint.steps(run_dir / "policy")) == before
    assert all(p_.read_bytes() == b for p_, b in files.items())


def test_a_failed_evaluation_does_not_cost_the_checkpoint_due(tmp_path, monkeypatch):
    """The eval env fails at the run's last evaluation (simulated): the error reaches the user, and the final
    checkpoint and policy, of a whole and finite state, are written as they would have been."""
    import tqc_jax.host_loop as host_loop
    from tqc_jax import checkpoint

    real, calls = host_loop.evaluate, {"n": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("the eval simulator broke")
        return real(*args, **kwargs)

    monkeypatch.setattr(host_loop, "evaluate", failing)
    with pytest.raises(RuntimeError, match="the eval simulator broke"):
        run(_cfg(tmp_path, "e", "total_env_steps=200", "warmup_steps=50", "learning_starts=50", "eval_every=100",
                 "checkpoint_every=100"))
    assert [s for s, _ in checkpoint.steps(tmp_path / "e" / "checkpoints")] == [100, 200]
    assert [s for s, _ in checkpoint.steps(tmp_path / "e" / "policy")] == [200]
    # the failed evaluation's row is written without it (a resume starts after its checkpoint: never again)
    rows = list(csv.DictReader((tmp_path / "e" / "metrics.csv").open()))
    assert [(r["env_steps"], r["eval_return_mean"] != "") for r in rows] == [("100", True), ("200", False)]


def test_presets_async_vectorization_and_clear_errors():
    from envs.gym_envs import make_gym

    for name, env_id in (("humanoid_v5", "Humanoid-v5"), ("walker2d_v5", "Walker2d-v5"),
                         ("halfcheetah_v5", "HalfCheetah-v5"), ("ant_v5", "Ant-v5"), ("hopper_v5", "Hopper-v5")):
        reference = gym.make(env_id)  # the MuJoCo v5 tasks of the TQC paper, on the CPU: gymnasium's own spaces
        sizes = (reference.observation_space.shape[0], reference.action_space.shape[0])
        reference.close()
        env = make_gym(name, 2)
        assert (env.observation_size, env.action_size) == sizes, name
        env.reset(seed=0)
        step = env.step(np.zeros((2, sizes[1])))
        assert step["valid"].all() and np.isfinite(step["reward"]).all() and step["next_obs"].shape == (2, sizes[0])
        env.close()
    assert sizes == (11, 3)  # Hopper-v5, as gymnasium documents it
    pendulum = make_gym("gym", 2, id="Pendulum-v1", vectorization="async")  # one process per env
    assert pendulum.reset(seed=0).shape == (2, 3)
    assert pendulum.step(np.ones((2, 1)))["next_obs"].shape == (2, 3)
    pendulum.close()
    with pytest.raises(ValueError, match="env=gym needs env.id="):
        make_gym("gym", 1)
    with pytest.raises(ValueError, match="'Pendulum-v7' is not a registered gymnasium id; did you mean Pendulum-v1"):
        make_gym("gym", 1, id="Pendulum-v7")
    with pytest.raises(ValueError, match=r"env.vectorization='threads' is invalid: must be one of \('sync', 'async'\)"):
        make_gym("gym", 1, id="Pendulum-v1", vectorization="threads")
    with pytest.raises(ValueError, match=r"env options \['foo'\] are not settings of env.id='Pendulum-v1'"):
        make_gym("gym", 1, id="Pendulum-v1", foo=1)
    with pytest.raises(ValueError, match="env=bipedal_walker is BipedalWalker-v3; env.id='Ant-v5' contradicts it"):
        make_gym("bipedal_walker", 1, id="Ant-v5")
    with pytest.raises(ValueError, match=r"env options \['foo'\] are not settings"):  # g is Pendulum-v1's: not named
        make_gym("gym", 1, id="Pendulum-v1", g=9.81, foo=1)
    with pytest.raises(ValueError, match="env.max_episode_steps=3 is not an option here: the time limit is "
                                         "env.episode_length"):
        make_gym("gym", 1, id="Pendulum-v1", max_episode_steps=3)
    with pytest.raises(ValueError, match=r"env.episode_length=0 is invalid: must be a positive integer or null"):
        make_gym("gym", 1, id="Pendulum-v1", episode_length=0)
    counted = make_gym("gym", np.int64(2), id="Pendulum-v1", episode_length=np.int64(7))  # a sweep's NumPy integers
    assert (counted.num_envs, counted.time_limit) == (2, 7) and type(counted.num_envs) is int
    counted.close()


def test_the_hardcore_preset_is_gymnasiums_hardcore_id_with_its_2000_step_limit():
    """BipedalWalkerHardcore-v3 is registered with max_episode_steps=2000; BipedalWalker-v3(hardcore=True) would
    keep v3's 1600 and cut Hardcore episodes 400 steps short of the published numbers'."""
    from envs.gym_envs import make_gym

    spec = gym.spec("BipedalWalkerHardcore-v3")
    env = make_gym("bipedal_walker_hardcore", 1)
    inner = env.env.envs[0]
    while not isinstance(inner, gym.wrappers.TimeLimit):
        inner = inner.env
    assert env.time_limit == inner._max_episode_steps == spec.max_episode_steps == 2000
    assert env.env.envs[0].unwrapped.hardcore
    env.close()
    make_gym("bipedal_walker_hardcore", 1, id="BipedalWalkerHardcore-v3").close()  # its own id agrees


class _F64Box(gym.Env):
    """A float64 action Box whose bounds float32 cannot hold (0.1, 0.3): the env asserts each action is inside."""

    action_space = gym.spaces.Box(np.zeros(2), np.array([0.1, 0.3]), dtype=np.float64)
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action)), action
        return np.zeros(1, np.float32), 0.0, False, False, {}


def test_actions_are_mapped_into_the_box_in_its_own_dtype():
    from envs.gym_envs import make_gym

    gym.register("TqcTestF64Box-v0", entry_point=_F64Box, max_episode_steps=5)
    try:
        env = make_gym("gym", 1, id="TqcTestF64Box-v0")
        env.reset(seed=0)
        for action in (np.ones((1, 2)), -np.ones((1, 2)), np.full((1, 2), 7.0)):
            mapped = env.scale_action(action)
            assert mapped.dtype == np.float64 and env.env.single_action_space.contains(mapped[0])
            env.step(action)  # the env's own check passes
        np.testing.assert_array_equal(env.scale_action(np.ones((1, 2))), [[0.1, 0.3]])
        env.close()
    finally:
        gym.registry.pop("TqcTestF64Box-v0")


def test_a_refused_gym_env_closes_what_it_made(monkeypatch):
    """A refused action space (CartPole's Discrete) on an async vector env leaves no worker process behind; a
    vector env that does not auto-reset at the next step (the host loop's assumption) is refused by its mode."""
    import multiprocessing

    from envs.gym_envs import make_gym

    before = set(multiprocessing.active_children())
    for _ in range(2):
        with pytest.raises(ValueError, match="has action space Discrete"):
            make_gym("gym", 3, id="CartPole-v1", vectorization="async")
    assert set(multiprocessing.active_children()) - before == set()
    real = gym.make_vec

    def same_step(*args, vector_kwargs=None, **kwargs):
        return real(*args, vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}, **kwargs)

    monkeypatch.setattr(gym, "make_vec", same_step)
    with pytest.raises(ValueError, match="autoreset mode SameStep: the host loop reads next-step auto-reset"):
        make_gym("gym", 2, id="Pendulum-v1")
    import envs

    with pytest.raises(ValueError, match="gymnasium env: it runs on the host"):
        envs.make("bipedal_walker", 2)


def test_both_walker_presets_select_tqc_plus_with_one_shared_set_of_settings():
    """env=bipedal_walker and env=bipedal_walker_hardcore alone give TQC+ (UTD, batch schedule, short warm-up),
    and the two resolved configs differ only in the env's name: one shared set, as the source's."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        easy, hard, plus, paper = (OmegaConf.to_container(compose("config", overrides=o), resolve=True) for o in (
            ["env=bipedal_walker"], ["env=bipedal_walker_hardcore"], ["env=bipedal_walker", "algo=tqc_plus"],
            ["env=bipedal_walker", "algo=tqc"]))
    assert easy == plus  # the preset's algorithm is tqc_plus ...
    assert paper["utd"] != easy["utd"] and paper["warmup_steps"] != easy["warmup_steps"]  # ... and algo= still wins
    assert easy["utd"] > 1 and easy["batch_size_start"] < easy["batch_size"]
    assert easy["n_step"] == 3 and paper["n_step"] == 3  # the presets' 3-step returns, under algo=tqc too
    assert easy.pop("env") == {**hard.pop("env"), "name": "bipedal_walker"}
    assert easy == hard


def test_box2d_walkers_build_without_pygame():
    """gymnasium 1.4's box2d package imports car_racing, which raises without pygame (the device's wheel set has
    none): BipedalWalker, both variants, must still build and step; only rendering needs pygame. A fresh process
    with pygame blocked, as on a machine without it."""
    code = (
        "import sys; sys.modules['pygame'] = None\n"
        "import numpy as np\n"
        "import gymnasium as gym\n"
        "from envs.gym_envs import make_gym\n"
        "for name in ('bipedal_walker', 'bipedal_walker_hardcore'):\n"
        "    env = make_gym(name, 2)\n"
        "    obs = env.reset(seed=0)\n"
        "    step = env.step(np.zeros((2, 4)))\n"
        "    print(name, obs.shape, bool(step['valid'].all()), bool(np.isfinite(step['reward']).all()))\n"
        "    env.close()\n"
        "print('hardcore terrain', gym.make('BipedalWalker-v3', hardcore=True).unwrapped.hardcore)\n"
        "try:\n"
        "    import gymnasium.envs.box2d.car_racing\n"
        "except Exception as err:\n"
        "    print('pygame blocked:', type(err).__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert lines == ["bipedal_walker (2, 24) True True", "bipedal_walker_hardcore (2, 24) True True",
                     "hardcore terrain True", "pygame blocked: DependencyNotInstalled"], out.stdout


def test_train_freq_runs_all_its_updates_in_one_call_every_n_vector_steps(tmp_path, monkeypatch):
    """SB3's train_freq: with 2 envs, utd 1 and train_freq 4, calls of 8 updates, one whenever 8 more transitions
    are owed (every 4 vector steps, later where reset steps store fewer), none in between: the schedule
    re-derived from the stored counts, and utd x stored transitions in all."""
    import tqc_jax.host_loop as host_loop

    calls = []
    real = host_loop.make_host_trainer

    def spy(*args, **kwargs):
        trainer = real(*args, **kwargs)

        def step(carry, packed, random, learn_now, batch_size):
            calls.append((int(packed[:, -1].sum()), learn_now))  # (transitions stored by this step, learned)
            return trainer.step(carry, packed, random, learn_now, batch_size)

        spy.trainer = trainer._replace(step=step)
        return spy.trainer

    monkeypatch.setattr("tqc_jax.run.make_host_trainer", spy)
    run_dir = run(_cfg(tmp_path, "tf", "train_freq=4", "total_env_steps=200", "warmup_steps=40",
                       "learning_starts=40", "batch_size=16", "eval_every=200", "checkpoint_every=200"))
    assert spy.trainer.cfg.updates_per_call == 8
    expected, steps, credit = [], 0, 0.0
    for n, _ in calls:  # the update credit by hand: learning from 40 stored transitions, 1 update owed per transition
        steps += n
        credit += n if steps >= 40 else 0
        expected.append(steps >= 40 and credit >= 8)
        credit -= 8 if expected[-1] else 0
    assert [learn for _, learn in calls] == expected
    learned = np.flatnonzero(expected)
    assert len(learned) >= 15 and np.diff(learned).min() >= 4  # 2 envs store at most 2 a step: 4 steps a call
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert int(rows[-1]["updates"]) == 8 * len(learned)
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=["env=pendulum", "train_freq=4", f"run_dir={tmp_path / 'd'}"])
    with pytest.raises(ValueError, match="train_freq=4 does not apply to on-device"):
        run(cfg)
    with pytest.raises(ValueError, match="train_freq=0 is invalid"):
        host_loop.HostConfig(train_freq=0)


def test_on_device_keys_are_refused_for_host_envs_and_back(tmp_path):
    with pytest.raises(ValueError, match="unroll_length=4 does not apply to gymnasium"):
        run(_cfg(tmp_path, "x", "unroll_length=4"))
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=["env=pendulum", "utd=3.0", f"run_dir={tmp_path / 'y'}"])
    with pytest.raises(ValueError, match="utd=3.0 does not apply to on-device"):
        run(cfg)


def _pendulum_cfg(run_dir, seed, *extra):
    """Pendulum-v1 (200-step episodes), two envs, tiny nets, 600 env steps: 400 of uniform warm-up (so
    both envs' first episodes), learning from step 300 (a metrics row at 250 comes before it)."""
    from hydra import compose, initialize_config_dir

    base = ["env=gym", "env.id=Pendulum-v1", "num_envs=2", "algo.n_critics=2", "algo.n_quantiles=5",
            "algo.n_dropped_per_critic=1", "algo.critic_hidden=[16,16]", "algo.actor_hidden=[16,16]", "eval_envs=2",
            "buffer_capacity=2000", "total_env_steps=600", "warmup_steps=400", "learning_starts=300", "batch_size=32",
            "scan_unroll=1", "normalize_obs=false", "eval_every=250", "checkpoint_every=600", f"seed={seed}",
            f"run_dir={run_dir}", "progress=false", "compilation_cache=null"]
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        return compose("config", overrides=base + list(extra))


@pytest.fixture(scope="module")
def lanes_run(tmp_path_factory):
    """Seeds 3 and 4 as two lanes of one process (two envs each), and each seed as its own run."""
    root = tmp_path_factory.mktemp("lanes")
    lanes = run(_pendulum_cfg(root / "lanes", 3, "num_seeds=2"))
    singles = {s: run(_pendulum_cfg(root / f"s{s}", s)) for s in (3, 4)}
    return lanes, singles


def test_lane_s_is_the_run_of_seed_plus_s(lanes_run):
    lanes, singles = lanes_run
    rows = list(csv.DictReader((lanes / "episodes.csv").open()))
    assert sorted({int(r["seed"]) for r in rows}) == [3, 4]
    for seed, single in singles.items():
        mine = [r for r in rows if int(r["seed"]) == seed]
        ref = list(csv.DictReader((single / "episodes.csv").open()))
        assert [int(r["episode"]) for r in mine] == [int(r["episode"]) for r in ref] == [1, 2]  # numbered per seed
        assert [int(r["env_steps"]) for r in mine] == [int(r["env_steps"]) for r in ref] == [400, 400]
        # both envs' first episodes are warm-up (uniform actions from the lane's own key, its envs seeded as
        # that seed's run seeds them): identical, env by env
        assert [float(r["return"]) for r in mine] == [float(r["return"]) for r in ref]
    # the two seeds differ (each lane has its own keys and envs), and evaluation is per lane plus the mean
    by_seed = {s: [float(r["return"]) for r in rows if int(r["seed"]) == s] for s in (3, 4)}
    assert by_seed[3][0] != by_seed[4][0]
    metrics = list(csv.DictReader((lanes / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in metrics] == [250, 500, 600] and metrics[0]["critic_loss"] in ("", None)
    last = metrics[-1]  # the policies learned from step 300 on, each lane from its own buffer:
    for s, single in singles.items():
        ref = list(csv.DictReader((single / "metrics.csv").open()))[-1]
        np.testing.assert_allclose(float(last[f"eval_return_mean_s{s}"]), float(ref["eval_return_mean"]), rtol=1e-3)
    assert float(last["eval_return_mean"]) == pytest.approx(
        (float(last["eval_return_mean_s3"]) + float(last["eval_return_mean_s4"])) / 2)
    # the plain min / max / std are those of all the lanes' episodes: with two eval envs a lane's two returns
    # are its mean ± its std
    episodes = [float(last[f"eval_return_mean_s{s}"]) + sign * float(last[f"eval_return_std_s{s}"])
                for s in (3, 4) for sign in (-1, 1)]
    assert float(last["eval_return_min"]) == pytest.approx(min(episodes))
    assert float(last["eval_return_max"]) == pytest.approx(max(episodes))
    assert float(last["eval_return_std"]) == pytest.approx(np.std(episodes))
    # each lane's learner metrics beside their mean over lanes (lanes of their own settings differ in them)
    for s, single in singles.items():
        ref = list(csv.DictReader((single / "metrics.csv").open()))[-1]
        for key in ("critic_loss", "alpha", "mean_q"):
            np.testing.assert_allclose(float(last[f"{key}_s{s}"]), float(ref[key]), rtol=1e-3)
    assert float(last["critic_loss"]) == pytest.approx((float(last["critic_loss_s3"]) + float(last["critic_loss_s4"])) / 2)
    lane_columns = [k for k in last if k.endswith("_s3")]  # each a plain column's name + _s3, vector metrics too
    assert any(re.fullmatch(r".*_\d+_s3", k) for k in lane_columns)  # a vector metric's element, e.g. _0_s3
    assert all(k[:-3] in last and k[:-3] + "_s4" in last for k in lane_columns)
    assert int(last["episodes"]) == len(rows)


def test_env_seeds_share_no_stream_between_seeds_or_lanes():
    """Lane s (and the run of seed s) seeds its envs apart from every other seed's: seed + i per env gave
    seeds 0 and 1 at 4 envs three of their four streams, the same initial states all run long."""
    from tqc_jax.host_loop import HostConfig, env_seeds, reset_seeds

    lanes = env_seeds(HostConfig(seed=0, num_seeds=3, num_envs=4), np.zeros(3, int))
    assert len(set(lanes)) == 12
    for s in range(3):  # lane s resets its envs as the run of seed s does
        assert env_seeds(HostConfig(seed=s, num_envs=4), np.zeros(1, int)) == lanes[4 * s:4 * s + 4]
    assert set(env_seeds(HostConfig(seed=0, num_envs=4), np.ones(1, int))).isdisjoint(lanes)  # a resume: new ones
    assert set(reset_seeds(0, 1, 0, 4)).isdisjoint(lanes)  # evaluation's are not training's
    env = GymVectorEnv("Pendulum-v1", num_envs=12)
    first = env.reset(seed=lanes)
    assert len(np.unique(first.round(6), axis=0)) == 12  # twelve initial states, none shared
    for _ in range(200):  # and after the 200-step episodes' resets (gymnasium's own generators): still apart
        step = env.step(np.zeros((12, 1), np.float32))
    assert np.all(step["truncated"]) and len(np.unique(step["next_obs"].round(6), axis=0)) == 12
    env.close()


def test_standalone_evaluations_of_two_seeds_reset_no_env_alike(lanes_run, monkeypatch):
    """`tqc_jax.evaluate` of a gym run with seed=0 and seed=1: each eval env is reset with its own SeedSequence
    seed, and the two evaluations share none (one int per evaluation, spread as int + i by gymnasium, gave
    seeds 0 and 1 all but one of their episodes' starts in common)."""
    from tqc_jax import host_loop
    from tqc_jax.evaluate import evaluate

    seen, real = [], host_loop.evaluate
    monkeypatch.setattr(host_loop, "evaluate", lambda *a: seen.append(a[-1]) or real(*a))
    for seed in (0, 1):
        evaluate(lanes_run[1][3], episodes=4, seed=seed)
    assert [len(s) for s in seen] == [4, 4] and len(set(seen[0]) | set(seen[1])) == 8


def test_loading_an_async_run_steps_its_evaluation_in_this_process(lanes_run, tmp_path, monkeypatch):
    """A run trained with async envs: load_policy's one env (made for the sizes) and an evaluation of more episodes
    than this process may use cores are sync vector envs, not a worker process per episode; the numbers are the
    same as the async envs' would be (sync and async step the same copies)."""
    import shutil

    from omegaconf import OmegaConf

    import envs.gym_envs as gym_envs
    from tqc_jax import load_policy
    from tqc_jax.evaluate import evaluate
    from tqc_jax.run import usable_cpus

    run_dir = tmp_path / "async"
    shutil.copytree(lanes_run[0], run_dir)
    cfg = OmegaConf.load(run_dir / "config.yaml")
    cfg.env.vectorization = "async"
    OmegaConf.save(cfg, run_dir / "config.yaml")
    made, real = [], gym_envs.make_gym
    monkeypatch.setattr(gym_envs, "make_gym", lambda *a, **k: made.append((a[1], k["vectorization"])) or real(*a, **k))
    load_policy(run_dir, lane=np.int64(1))  # a sweep's NumPy integer picks the lane; the policy files: no env
    assert made == []
    load_policy(run_dir, lane=1, step=600)  # from the checkpoint: one env for the sizes, made in this process
    many = usable_cpus() + 1
    result = evaluate(run_dir, episodes=many, lane=1)
    assert made == [(1, "sync"), (many, "sync")]
    made.clear()
    short = evaluate(run_dir, episodes=2, lane=1, episode_length=20)  # within the cores: as trained
    assert made == [(2, "async")] if usable_cpus() >= 2 else [(2, "sync")]
    assert result["episodes"] == many
    assert (result["episode_length"], short["episode_length"], short["eval_length_max"]) == (None, 20, 20)


def test_lanes_resume_per_seed_and_load_each_lanes_policy(lanes_run):
    from tqc_jax import load_policy
    from tqc_jax.run import resume_config

    import shutil

    lanes, singles = lanes_run
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    for lane, seed in enumerate((3, 4)):  # before the resume: lane k's policy is seed 3 + k's run's
        np.testing.assert_allclose(load_policy(lanes, lane=lane)(obs), load_policy(singles[seed])(obs), atol=1e-4)
    with pytest.raises(ValueError, match=r"lane=2 is invalid: this run's lanes are 0..1 \(seeds 3..4\)"):
        load_policy(lanes, lane=2)
    with pytest.raises(ValueError, match="lane=1 is invalid: this run has one seed"):
        load_policy(singles[3], lane=1)
    copy = lanes.parent / "lanes_resumed"  # the fixture's run stays as it was for the other test
    shutil.copytree(lanes, copy)
    with pytest.raises(ValueError, match=r"lane_hparams=.* differs from the run's lane_hparams=None"):
        resume_config(copy, ["lane_hparams={gamma:[0.9,0.9]}", "total_env_steps=1000"])
    # a caller's own config is checked against the run's saved one as the command line's is
    with pytest.raises(ValueError, match=r"lane_hparams=\{'gamma': \[0.9, 0.9\]\} differs from the run's"):
        run(resume_config(copy, ["total_env_steps=1000"]) | {"lane_hparams": {"gamma": [0.9, 0.9]}})
    with pytest.raises(ValueError, match=r"num_seeds=3 differs from the run's num_seeds=2: .*a resume cannot change"):
        run(resume_config(copy, ["num_seeds=3", "total_env_steps=1000"]))
    assert not list(copy.glob("config_before_step_*.yaml"))  # a refused resume records none of its overrides
    run(resume_config(copy, ["total_env_steps=1000"]))
    rows = list(csv.DictReader((copy / "episodes.csv").open()))
    for seed in (3, 4):
        mine = [r for r in rows if int(r["seed"]) == seed]
        assert [int(r["episode"]) for r in mine] == [1, 2, 3, 4]  # each env's next episode after the resume
        assert [int(r["env_steps"]) for r in mine] == [400, 400, 1000, 1000]
    metrics = list(csv.DictReader((copy / "metrics.csv").open()))
    assert int(metrics[-1]["env_steps"]) == 1000 and int(metrics[-1]["updates"]) > int(metrics[2]["updates"])


def test_host_loop_run_refuses_a_state_whose_lane_settings_contradict_its_config(tmp_path):
    """host_loop.run called directly (embedding) with a state of other lane_hparams than its trainer's config."""
    from omegaconf import OmegaConf

    from tqc_jax import host_loop
    from tqc_jax.run import build, close_envs, initial_key

    def built(gammas):
        cfg = OmegaConf.to_container(_cfg(tmp_path, "l", "num_seeds=2", f"lane_hparams={{gamma:{gammas}}}"),
                                     resolve=True)
        return build(cfg, train_env=False)

    (trainer_a, cfg_a, _), (trainer_b, _, _) = built("[0.99,0.9]"), built("[0.9,0.9]")
    try:
        state = trainer_a.init(initial_key(cfg_a))
        host_loop.check_state(trainer_a, None, state)  # its own state passes
        with pytest.raises(ValueError, match=r"lane_hparams.gamma=\[0.9, 0.9\] contradicts the state being "
                                             r"continued, which has \[0.99\d*, 0.(9|89)\d*\]"):
            host_loop.check_state(trainer_b, None, state)
    finally:
        close_envs(trainer_a), close_envs(trainer_b)


def test_policy_noise_replays_a_checkpoints_policy_as_evaluation_does_and_adds_the_noise(lanes_run):
    """benchmarks/policy_noise.py at noise scale 0 is the run's own evaluation (host_loop.evaluate: the same policy,
    env seeds and action scaling, Pendulum's [-2, 2]); scale 1 samples; lane 1 of a run with lanes is seed 4's run."""
    import importlib.util

    from tqc_jax import host_loop
    from tqc_jax.run import close_envs, load_run

    spec = importlib.util.spec_from_file_location("policy_noise", REPO / "benchmarks" / "policy_noise.py")
    policy_noise = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(policy_noise)
    lanes, singles = lanes_run
    rows = policy_noise.replay(singles[4], 600, [0.0, 1.0], episodes=3, seed=11)
    _, trainer, step, loaded = load_run(singles[4], 3)
    try:
        ref = host_loop.evaluate(trainer, trainer.eval_env, loaded.agent, loaded.obs_stats, 11)
    finally:
        close_envs(trainer)
    assert step == 600
    det = np.array([r["ret"] for r in rows if r["scale"] == 0.0])
    noisy = np.array([r["ret"] for r in rows if r["scale"] == 1.0])
    assert [r["length"] for r in rows] == [200] * 6 and not any(r["fell"] for r in rows)
    np.testing.assert_allclose([det.mean(), det.min(), det.max()],
                               [ref["eval_return_mean"], ref["eval_return_min"], ref["eval_return_max"]], rtol=1e-4)
    assert np.all(np.abs(noisy - det) > 1e-3)  # the same env seeds; only the noise differs
    table = policy_noise.summary(rows, good=det.max())
    assert [(t[0], t[1], t[2]) for t in table] == [(600, 0.0, 3), (600, 1.0, 3)]
    assert table[0][3] == pytest.approx(det.mean()) and table[0][6] == pytest.approx(1 / 3)
    lane = policy_noise.replay(lanes, 600, [0.0], episodes=3, seed=11, lane=1)
    np.testing.assert_allclose([r["ret"] for r in lane], det, rtol=1e-3)
    with pytest.raises(ValueError, match=r"--steps: 599 has no checkpoint .*step_600"):
        policy_noise.replay(singles[4], 599, [0.0], episodes=1, seed=0)
    with pytest.raises(ValueError, match=r"--scales='1,-1' is invalid"):
        policy_noise.parse_numbers("1,-1", "scales")


def test_render_of_a_gym_run_is_a_video_of_its_policys_episode(lanes_run, tmp_path):
    """`evaluate render=true` on a gymnasium run: one episode of lane 1's deterministic policy, each frame from the
    env's own rgb_array renderer (pygame for Pendulum). Reference: a fresh Pendulum-v1 reset with the same seed,
    stepped with `load_policy`'s actions mapped onto [-2, 2]."""
    import json
    import shutil

    from PIL import Image

    from tqc_jax import load_policy
    from tqc_jax.evaluate import evaluate

    run_dir = tmp_path / "lanes"
    shutil.copytree(lanes_run[0], run_dir)  # the fixture's run stays as it was for the other tests
    result = evaluate(run_dir, episodes=1, render=True, seed=5, lane=1)
    policy = load_policy(run_dir, lane=1)
    env = gym.make("Pendulum-v1", render_mode="rgb_array")
    obs, _ = env.reset(seed=5)
    ref_return, ref_frames = 0.0, [env.render()]
    for _ in range(200):
        obs, reward, terminated, truncated, _ = env.step(2.0 * np.asarray(policy(obs[None].astype(np.float32)))[0])
        ref_return += float(reward)
        ref_frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    render = result["render"]
    assert render["steps"] == 200 and render["episode_return"] == pytest.approx(ref_return, rel=1e-4)
    assert json.loads((run_dir / "evaluation_lane1.json").read_text())["render"] == render
    assert render["video"] == "render_lane1.gif"  # lane 1's own file, named relative to the run directory
    video = Image.open(run_dir / render["video"])  # no ffmpeg here: a GIF, frames scaled to 320 wide
    frames, ms = [], 0  # Pillow merges equal consecutive frames into one, adding up their durations;
    # Pendulum's 30 fps: 201 frames play in 6.7 s, the frame times in the GIF's 10-ms steps (30 or 40 ms)
    for i in range(video.n_frames):
        video.seek(i)
        frames.append(np.asarray(video.convert("RGB")))
        ms += video.info["duration"]
    assert len(ref_frames) == 201 and ms == 6700 and frames[0].shape == (320, 320, 3)
    first = np.asarray(Image.fromarray(ref_frames[0]).resize((320, 320)), np.float64)
    assert np.abs(frames[0] - first).mean() < 8  # the reference's first frame, up to the GIF's palette
    assert any(np.abs(f - frames[0]).mean() > 1 for f in frames[1:])  # and the pendulum moves


def test_render_with_action_repeat_holds_each_action_and_plays_at_real_speed(lanes_run, tmp_path):
    """The lanes run's config with env.action_repeat=2 (its policy does not depend on it): the render steps Pendulum
    with each policy action held for 2 simulator steps, one frame per agent step (100 steps and 101 frames for the
    200-step limit) shown at 15 fps, so the GIF still plays 6.7 s; its return is the env's, summed over sub-steps."""
    import shutil

    from omegaconf import OmegaConf
    from PIL import Image

    from tqc_jax import load_policy
    from tqc_jax.evaluate import evaluate

    run_dir = tmp_path / "lanes"
    shutil.copytree(lanes_run[0], run_dir)
    cfg = OmegaConf.load(run_dir / "config.yaml")
    cfg.env.action_repeat = 2
    OmegaConf.save(cfg, run_dir / "config.yaml")
    render = evaluate(run_dir, episodes=1, render=True, seed=5, lane=1)["render"]
    policy = load_policy(run_dir, lane=1)
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=5)
    ref_return, agent_steps, ended = 0.0, 0, False
    while not ended:
        action = 2.0 * np.asarray(policy(obs[None].astype(np.float32)))[0]
        agent_steps += 1
        for _ in range(2):
            obs, reward, terminated, truncated, _ = env.step(action)
            ref_return += float(reward)
            if ended := terminated or truncated:
                break
    env.close()
    assert agent_steps == render["steps"] == 100 and render["episode_return"] == pytest.approx(ref_return, rel=1e-4)
    video = Image.open(run_dir / render["video"])
    ms = 0
    for i in range(video.n_frames):
        video.seek(i)
        ms += video.info["duration"]
    assert ms == 6730  # 101 frames at 15 fps, in the GIF's 10-ms steps


@pytest.mark.parametrize("fps,every", [(30, 1), (50, 1), (20, 1), (67, 2), (125, 3), (500, 10)])
def test_gif_frame_times_play_at_real_speed(fps, every):
    """A GIF's frame times are 10-ms steps and browsers play one under 20 ms at 100 ms: above 50 fps only every
    k-th frame is kept, and the kept frames' times add up to the episode's length at real speed."""
    from tqc_jax.evaluate import gif_durations, gif_timing

    k, kept_fps = gif_timing(fps)
    assert (k, kept_fps) == (every, pytest.approx(fps / every)) and kept_fps <= 50
    frames = 1001 // k + 1
    durations = gif_durations(frames, kept_fps)
    assert len(durations) == frames and min(durations) >= 20 and all(d % 10 == 0 for d in durations)
    assert abs(sum(durations) - 1000 * frames / kept_fps) <= 5  # within the last step's rounding
    assert max(durations) - min(durations) <= 10


def test_an_mp4_writer_that_cannot_encode_falls_back_to_a_gif(tmp_path, monkeypatch):
    """imageio's writer may open and fail only on its first frame (an ffmpeg plugin without its binary): the
    partial mp4 goes and the episode is a GIF, every frame in it."""
    import types

    from PIL import Image

    from tqc_jax.evaluate import _save_frames

    class Broken:
        def append_data(self, frame):
            raise RuntimeError("no ffmpeg binary")

        def close(self):
            pass

    def get_writer(path, fps):
        Path(path).write_bytes(b"partial")
        return Broken()

    v2 = types.SimpleNamespace(get_writer=get_writer)
    monkeypatch.setitem(sys.modules, "imageio", types.SimpleNamespace(v2=v2))
    monkeypatch.setitem(sys.modules, "imageio.v2", v2)
    frames = [np.full((40, 60, 3), 40 * i, np.uint8) for i in range(5)]
    path = _save_frames(iter(frames), 30, tmp_path)
    assert path == "render.gif" and sorted(p.name for p in tmp_path.iterdir()) == ["render.gif"]
    assert Image.open(tmp_path / path).n_frames == 5


def test_num_seeds_is_validated_and_host_only(tmp_path):
    from hydra import compose, initialize_config_dir

    from tqc_jax.host_loop import HostConfig

    with pytest.raises(ValueError, match="num_seeds=0 is invalid"):
        HostConfig(num_seeds=0)
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        gym_cfg = compose("config", overrides=["env=gym", "env.id=Pendulum-v1", "n_step=201",
                                               f"run_dir={tmp_path / 'n'}"])
    with pytest.raises(ValueError, match=r"n_step=201 is invalid: must be <= the episode's time limit 200"):
        run(gym_cfg)  # Pendulum-v1's max_episode_steps
    with pytest.raises(ValueError, match=r"batch_size=300 is invalid: must be <= buffer_capacity=200"):
        HostConfig(batch_size=300, buffer_capacity=200)
    with pytest.raises(ValueError, match=r"batch_growth_updates=100 needs batch_size_start"):
        HostConfig(batch_growth_updates=100)
    with pytest.raises(ValueError, match=r"buffer_capacity=2147483648 is invalid: must be an integer in \[1, 2147483648\)"):
        HostConfig(buffer_capacity=2**31)
    with pytest.raises(ValueError, match=r"batch_size_start=32 needs batch_size_steps >= 2 .*got 1"):
        HostConfig(batch_size_start=32, batch_size=256, batch_growth_updates=100, batch_size_steps=1)
    with pytest.raises(ValueError, match=r"batch_size_start=32 needs batch_growth_updates > 0"):
        HostConfig(batch_size_start=32, batch_size=256)  # a schedule that would never run
    assert HostConfig(batch_size_start=256, batch_size=256).batch_sizes == (256,)  # equal: a constant batch
    HostConfig(seed=2**32 - 2, num_seeds=2)  # the last lane's seed is 2**32 - 1
    with pytest.raises(ValueError, match=r"seed=4294967295 is invalid: must be an integer in \[0, 4294967295\)"):
        HostConfig(seed=2**32 - 1, num_seeds=2)
    with pytest.raises(ValueError, match=r"lane_hparams.n_dropped_per_critic=1.5 is invalid: must be an integer"):
        HostConfig(num_seeds=2, lane_hparams={"n_dropped_per_critic": [1.5, 2]})
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=["env=pendulum", "num_seeds=3", f"run_dir={tmp_path / 'y'}"])
    with pytest.raises(ValueError, match="num_seeds=3 does not apply to on-device"):
        run(cfg)


def test_lane_hparams_give_each_lane_its_own_traced_settings():
    """Lane 1 of lanes with gamma [0.99, 0.5] learns as a one-seed learner configured with gamma 0.5."""
    import jax

    from tqc_jax.config import TQCConfig
    from tqc_jax.host_loop import HostConfig, initial_key, lane, make_host_trainer
    from tqc_jax.tqc import make_tqc

    small = dict(n_critics=2, n_quantiles=5, n_dropped_per_critic=1, critic_hidden=(16,), actor_hidden=(16,))
    kw = dict(batch_size=8, buffer_capacity=64, warmup_steps=0, learning_starts=0, scan_unroll=1, utd=2.0)
    lanes_cfg = HostConfig(seed=5, num_seeds=2, lane_hparams={"gamma": [0.99, 0.5], "critic_lr": [3e-4, 1e-3]}, **kw)
    lanes = make_host_trainer(3, 1, make_tqc(TQCConfig(**small), 3, 1), lanes_cfg)
    one_cfg = HostConfig(seed=6, **kw)
    one = make_host_trainer(3, 1, make_tqc(TQCConfig(**small, gamma=0.5, critic_lr=1e-3), 3, 1), one_cfg)
    a, b = lanes.init(initial_key(lanes_cfg)), one.init(initial_key(one_cfg))
    np.testing.assert_allclose(a.agent.hparams.gamma, [0.99, 0.5])
    np.testing.assert_allclose(a.agent.hparams.tau, [0.005, 0.005])  # the others keep the config's value
    rows = np.random.default_rng(0).normal(size=(16, lanes.row_size + 1)).astype(np.float32)
    rows[:, -1] = 1.0
    carry_a = (a.agent, a.buffer, a.obs_stats, a.key)
    carry_b = (b.agent, b.buffer, b.obs_stats, b.key)
    for t in range(4):  # rows 2t, 2t+1 to the two lanes; lane 1's rows to the one-seed learner
        carry_a, _, _ = lanes.step(carry_a, rows[2 * t:2 * t + 2], False, t >= 2, 8)
        carry_b, _, _ = one.step(carry_b, rows[2 * t + 1:2 * t + 2], False, t >= 2, 8)
    got, want = lane(carry_a[0], 1, lanes_cfg), carry_b[0]
    assert int(got.step) == int(want.step) == 4
    for x, y in zip(jax.tree.leaves(got.critic_params), jax.tree.leaves(want.critic_params)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"lane_hparams.gamma=\[0.9\] is invalid: must be a list of num_seeds=2"):
        HostConfig(num_seeds=2, lane_hparams={"gamma": [0.9]})
    with pytest.raises(ValueError, match="lane_hparams has unknown key 'lr'"):
        HostConfig(num_seeds=2, lane_hparams={"lr": [0.1, 0.2]})
    with pytest.raises(ValueError, match="it needs num_seeds >= 2 lanes"):
        HostConfig(lane_hparams={"gamma": [0.9]})
    with pytest.raises(ValueError, match=r"lane_hparams.gamma=1.5 is invalid: must be in \[0.0, 1.0\)"):
        HostConfig(num_seeds=2, lane_hparams={"gamma": [0.9, 1.5]})
    with pytest.raises(ValueError, match="lane_hparams=.* is invalid: must be a mapping"):
        HostConfig(num_seeds=2, lane_hparams=[0.9, 0.5])
    bad = HostConfig(num_seeds=2, lane_hparams={"n_dropped_per_critic": [1, 5]}, **kw)
    with pytest.raises(ValueError, match=r"n_dropped_per_critic=\[1.0, 5.0\] is invalid: each must be in \[0, 5\)"):
        make_host_trainer(3, 1, make_tqc(TQCConfig(**small), 3, 1), bad).init(initial_key(bad))
    import jax.numpy as jnp

    # NumPy and JAX scalars are the numbers they hold, as algo.* takes them
    typed = HostConfig(num_seeds=2, lane_hparams={"gamma": np.array([0.99, 0.98], np.float32),
                                                  "n_dropped_per_critic": jnp.arange(2)})
    assert dict(typed.lane_hparams) == {"gamma": (pytest.approx(0.99), pytest.approx(0.98)),
                                        "n_dropped_per_critic": (0.0, 1.0)}
    for one in (np.array(0.99), jnp.asarray(0.99)):  # a single number, not one per lane: the usual refusal
        with pytest.raises(ValueError, match=r"lane_hparams.gamma=0.99.* is invalid: must be a list of num_seeds=2"):
            HostConfig(num_seeds=2, lane_hparams={"gamma": one})


@pytest.mark.parametrize("algo, values, message", [
    ("tqc", "[1,30]", r"lane_hparams.n_dropped_per_critic=\[1, 30\] is invalid: each must be in \[0, 5\)"),
    ("sac", "[1,2]", r"lane_hparams.n_dropped_per_critic does not apply to this algorithm \(SACConfig has no")])
def test_lane_hparams_the_algorithm_cannot_take_are_refused_before_the_run_directory(tmp_path, algo, values, message):
    """Before, these passed every config check and failed in `init`, with the run directory already written
    (config.yaml, policy.json) and a sweep's pre-check blind to them."""
    from tqc_jax.run import ConfigError, check_sweep

    from hydra import compose, initialize_config_dir

    point = ["env=gym", "env.id=Pendulum-v1", f"algo={algo}", "algo.critic_hidden=[16]", "algo.actor_hidden=[16]",
             "num_seeds=2", f"+lane_hparams={{n_dropped_per_critic:{values}}}"] + (
        ["algo.n_quantiles=5"] if algo == "tqc" else [])
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=point + [f"run_dir={tmp_path / 'r'}", "progress=false"])
    with pytest.raises(ConfigError, match=message):
        run(cfg)
    assert not (tmp_path / "r").exists()
    with pytest.raises(SystemExit, match=message):
        check_sweep(["-m", *point, "seed=0,1"])


class SeedLength(gym.Env):
    """Episodes of 3 + (seed % 4) steps, the seed being the one of the env's first reset."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.length, self.t = 3, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.length = 3 + seed % 4
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.full(3, self.t, np.float32), 1.0, self.t >= self.length, False, {}


gym.register("TqcSeedLength-v0", entry_point=SeedLength)


def test_a_stop_rule_waits_for_every_lane(tmp_path):
    """Lane 0 (seed 7: 3-step episodes) reaches max_episodes long before lane 1 (seed 8: 4 steps) does;
    the run stops only once lane 1 has too, and lane 0 trains on meanwhile."""
    from tqc_jax.host_loop import reset_seeds

    # each lane's env is reset once with its first seed (SeedLength's length follows from it)
    assert [3 + reset_seeds(s, 0, 0, 1)[0] % 4 for s in (7, 8)] == [3, 4]
    run_dir = run(_cfg(tmp_path, "stop", "env.id=TqcSeedLength-v0", "num_envs=1", "num_seeds=2", "seed=7",
                       "max_episodes=12", "total_env_steps=100000", "warmup_steps=20", "learning_starts=20",
                       "eval_every=100000", "checkpoint_every=100000"))
    rows = list(csv.DictReader((run_dir / "episodes.csv").open()))
    lengths = {s: [int(r["length"]) for r in rows if int(r["seed"]) == s] for s in (7, 8)}
    assert set(lengths[7]) == {3} and set(lengths[8]) == {4}
    # an episode of L steps takes L + 1 vector steps (the next-step reset): lane 1's 12 take 60, in
    # which lane 0 ends 15 of its own (a stop at the first lane to get there would give 12 and 9)
    assert len(lengths[8]) == 12 and len(lengths[7]) == 15


def test_stacked_metrics_read_back_each_metric_with_its_shape_and_lanes():
    """stack_metrics / StackedMetrics: every metric back under its name with its own shape and values, with
    and without a leading lane axis (the vmapped step's), from ONE array; unknown names raise KeyError."""
    import jax
    import jax.numpy as jnp

    from tqc_jax.host_loop import StackedMetrics, stack_metrics

    ref = {"loss": np.float32(1.5), "per_critic": np.array([2.0, 3.0], np.float32), "count": np.int32(7),
           "alpha": np.float32(-0.25)}
    layout, values = stack_metrics({k: jnp.asarray(v) for k, v in ref.items()})
    got = StackedMetrics(layout, values)
    assert values.shape == (5,) and list(got) == sorted(ref) and len(got) == 4
    for k, v in ref.items():
        assert got[k].shape == np.shape(v)
        np.testing.assert_array_equal(got[k], np.asarray(v, np.float32))
    with pytest.raises(KeyError):
        got["entropy"]
    lanes = {k: np.stack([np.asarray(v, np.float32), np.asarray(v, np.float32) * 10 + 1]) for k, v in ref.items()}
    stacked = jax.vmap(lambda m: stack_metrics(m)[1])({k: jnp.asarray(v) for k, v in lanes.items()})
    got = StackedMetrics(layout, stacked)
    for k, v in lanes.items():
        assert got[k].shape == v.shape
        np.testing.assert_array_equal(got[k], v)


def test_a_learning_step_returns_its_metrics_as_one_array():
    """The learning step's results are the carry, the action and ONE metrics array (each result costs the
    call on the host), read back as the update's own metrics: its names and shapes, finite values."""
    import jax

    from tqc_jax.config import TQCConfig
    from tqc_jax.host_loop import HostConfig, StackedMetrics, initial_key, make_host_trainer
    from tqc_jax.tqc import make_tqc

    small = dict(n_critics=2, n_quantiles=5, n_dropped_per_critic=1, critic_hidden=(16,), actor_hidden=(16,))
    cfg = HostConfig(batch_size=8, buffer_capacity=64, warmup_steps=0, learning_starts=0, scan_unroll=1)
    agent = make_tqc(TQCConfig(**small), 3, 1)
    trainer = make_host_trainer(3, 1, agent, cfg)
    st = trainer.init(initial_key(cfg))
    carry = (st.agent, st.buffer, st.obs_stats, st.key)
    rows = np.random.default_rng(0).normal(size=(1, trainer.row_size + 1)).astype(np.float32)
    rows[:, -1] = 1.0
    for _ in range(8):
        carry, _, _ = trainer.step(carry, rows, False, False, 8)
    n_carry = len(jax.tree.leaves(carry))
    out = trainer.step(carry, rows, False, True, 8)  # the carry is donated: only `out` is read from here on
    assert len(jax.tree.leaves(out)) == n_carry + 2
    metrics = out[2]
    assert isinstance(metrics, StackedMetrics)
    batch = buffer.sample(out[0][1], jax.random.key(0), (8,))
    _, want = jax.eval_shape(agent.update_fn, out[0][0], batch)
    assert sorted(metrics) == sorted(want)
    for k, v in want.items():
        assert metrics[k].shape == v.shape and np.all(np.isfinite(metrics[k])), k


def test_the_random_flag_costs_the_step_no_transfer_and_no_program_of_its_own():
    """A Python (or NumPy) bool `random` is passed as one of two arrays already on the device: with the rows
    already there too, a step makes no host-to-device transfer at all (JAX's transfer guard would raise on
    the bool's), and whether the flag comes as a bool, a NumPy bool or a JAX array, each step keeps ONE
    compiled program."""
    import jax
    import jax.numpy as jnp

    from tqc_jax.config import TQCConfig
    from tqc_jax.host_loop import HostConfig, initial_key, make_host_trainer
    from tqc_jax.tqc import make_tqc

    small = dict(n_critics=2, n_quantiles=5, n_dropped_per_critic=1, critic_hidden=(16,), actor_hidden=(16,))
    cfg = HostConfig(batch_size=4, buffer_capacity=64, warmup_steps=0, learning_starts=0, scan_unroll=1)
    trainer = make_host_trainer(3, 1, make_tqc(TQCConfig(**small), 3, 1), cfg)
    st = trainer.init(initial_key(cfg))
    carry = (st.agent, st.buffer, st.obs_stats, st.key)
    rows = np.zeros((1, trainer.row_size + 1), np.float32)
    rows[:, -1] = 1.0
    rows = jnp.asarray(rows)
    for learn in (False, True):
        for flag in (True, False, np.bool_(True), jnp.asarray(False)):
            with jax.transfer_guard_host_to_device("disallow"):
                carry, action, _ = trainer.step(carry, rows, flag, learn, 4)
            assert np.all(np.abs(np.asarray(action)) <= 1.0)
    assert trainer.store_programs() == 1 and trainer.compiled_programs() == {4: 1}


def test_warm_up_actions_are_uniform_whatever_the_policy_and_come_while_the_loop_says_so(tmp_path, monkeypatch):
    """The random flag gives uniform actions on [-1, 1] even from an actor whose every output saturates at +1
    (so they cannot be the policy's), and the loop raises the flag exactly while fewer than `warmup_steps`
    transitions are stored (an untrained policy's tanh-squashed actions look nearly uniform, so the histogram
    of a run's actions alone could not tell)."""
    import jax

    from tqc_jax.config import TQCConfig
    from tqc_jax.host_loop import HostConfig, initial_key, make_host_trainer
    from tqc_jax.tqc import make_tqc

    small = dict(n_critics=2, n_quantiles=5, n_dropped_per_critic=1, critic_hidden=(16,), actor_hidden=(16,))
    cfg = HostConfig(batch_size=4, buffer_capacity=64)
    trainer = make_host_trainer(3, 2, make_tqc(TQCConfig(**small), 3, 2), cfg)
    st = trainer.init(initial_key(cfg))
    # the output layer's bias (mean, log_std) = (+10, -5): the policy's pre-tanh mean far above 0, its std small
    biased = jax.tree.map(lambda x: np.array([10.0, 10.0, -5.0, -5.0], np.float32) if x.shape == (4,) else x,
                          st.agent.actor_params)
    obs = np.random.default_rng(0).normal(size=(4000, 3)).astype(np.float32)
    key = jax.random.key(5)
    policy = np.asarray(trainer.first_action(biased, st.obs_stats, obs, key, False))
    assert policy.mean() > 0.9  # the policy's actions sit at the top of the box
    warm = np.asarray(trainer.first_action(biased, st.obs_stats, obs, key, True)).ravel()
    assert np.all(np.abs(warm) <= 1)
    counts = np.histogram(warm, bins=8, range=(-1, 1))[0] / warm.size
    assert np.all(np.abs(counts - 1 / 8) < 0.02), counts  # 8,000 draws: each eighth within 2 points of 1/8

    import tqc_jax.host_loop as host_loop

    calls = []
    real = host_loop.make_host_trainer

    def spy(*args, **kwargs):
        built = real(*args, **kwargs)

        def step(carry, packed, random, learn_now, batch_size):
            calls.append((int(packed[:, -1].sum()), bool(random)))  # (transitions this step stores, the flag)
            return built.step(carry, packed, random, learn_now, batch_size)

        return built._replace(step=step)

    monkeypatch.setattr("tqc_jax.run.make_host_trainer", spy)
    run(_cfg(tmp_path, "warm", "total_env_steps=120", "warmup_steps=50", "learning_starts=1000",
             "eval_every=1000", "checkpoint_every=1000"))
    stored = np.cumsum([c[0] for c in calls])  # transitions stored after each step: the next action's flag
    assert [c[1] for c in calls] == list(stored < 50) and 0 < sum(stored < 50) < len(calls)


@pytest.mark.parametrize("n", [2, 3])
def test_host_n_step_transitions_match_a_numpy_reference_and_skip_reset_steps(n):
    """NStepPacker on the scripted env (episodes alternately terminate at t = 3 and hit the 5-step time limit;
    reward 1 a step): after the first n − 1 vector steps (the window filling: no row kept), each env's row
    is the n-step transition that starts n − 1 steps earlier, re-derived in NumPy from the one-step rows;
    a start on a next-step auto-reset step stores nothing, and no sum crosses an episode's end."""
    from tqc_jax.host_loop import NStepPacker

    gamma, envs_n, steps = 0.9, 2, 40
    env = GymVectorEnv("TqcScripted-v0", num_envs=envs_n)
    obs = env.reset(seed=0)
    packer = NStepPacker(n, envs_n, 3, 2, np.full(envs_n, gamma))
    one_step, multi = [], []
    packed1 = np.empty((envs_n, 3 + 2 + 2 + 3 + 1), np.float32)
    packed = np.empty((envs_n, 3 + 2 + 2 + 3 + 1 + 3), np.float32)  # and the envs' current obs
    for _ in range(steps):
        action = np.zeros((envs_n, 2), np.float32)
        step = env.step(action)
        one_step.append(fill_packed(packed1, obs, action, step, 1.0).copy())
        multi.append(packer.fill(packed, obs, action, step, 1.0).copy())
        np.testing.assert_array_equal(multi[-1][:, -3:], step["next_obs"])  # what the policy acts on next
        multi[-1] = multi[-1][:, :-3]
        obs = step["next_obs"]
    one_step, multi = np.array(one_step), np.array(multi)  # (steps, envs, 11)
    assert (multi[: n - 1, :, -1] == 0).all() and (one_step[: n - 1, :, -1] == 1).all()  # the filling keeps none
    assert [packer.complete] == [True]
    checked = 0
    for e in range(envs_n):
        for s in range(0, steps - n + 1):
            row = multi[s + n - 1, e]
            if one_step[s, e, -1] == 0:  # a reset step starts nothing
                assert row[-1] == 0
                continue
            reward = 0.0
            for i in range(n):
                r = one_step[s + i, e]
                reward += gamma**i * r[5]
                ended = r[6] == 0 or r[8] == 5  # terminated, or the time limit's last step
                if ended or i == n - 1:
                    break
            assert row[-1] == 1 and row[0] == one_step[s, e, 0] and row[1] == one_step[s, e, 1]
            np.testing.assert_allclose(row[5], reward, rtol=1e-6)
            np.testing.assert_allclose(row[6], gamma**i * r[6], rtol=1e-6)
            np.testing.assert_array_equal(row[7:10], r[7:10])
            assert row[7] == row[0]  # the same episode: no sum links two episodes
            checked += 1
    assert checked > 40
    d = multi[n - 1:, :, 6][multi[n - 1:, :, -1] == 1]
    assert (d == 0).any() and np.isclose(d, gamma ** (n - 1)).any() and (d > gamma ** (n - 1) + 1e-6).any()


def test_a_host_run_with_n_step_learns_its_schedule(tmp_path):
    """n_step through the CLI config: the run goes through, with the usual update count."""
    run_dir = run(_cfg(tmp_path, "n3", "n_step=3", "total_env_steps=200", "warmup_steps=40", "learning_starts=40",
                       "batch_size=16", "eval_every=200", "checkpoint_every=200"))
    last = list(csv.DictReader((run_dir / "metrics.csv").open()))[-1]
    assert int(last["env_steps"]) == 200 and int(last["updates"]) > 0 and last["critic_loss"] not in ("", None)


def test_a_host_n_step_run_learns_from_its_first_stored_rows_not_before(tmp_path, monkeypatch):
    """TQC+'s gate (learning_starts=null: learn once the buffer holds one batch) with n_step=3: the window's two
    filling steps store nothing, so the first update waits for one batch of stored rows, not of env steps
    (batch 2: at the first vector step the env steps reach it and the buffer is empty, its samples NaN;
    batch 32 at 8 envs: 32 env steps hold 16 rows)."""
    import tqc_jax.host_loop as host_loop

    first = []

    def make(*args):
        trainer = host_loop.make_host_trainer(*args)
        real_step = trainer.step

        def step(carry, packed, random, learn_now, batch_size):
            out = real_step(carry, packed, random, learn_now, batch_size)
            if learn_now and not first:
                first.append((int(np.asarray(out[0][1].size)), batch_size))  # carry[1]: the buffer after the step
            return out
        return trainer._replace(step=step)

    monkeypatch.setattr("tqc_jax.run.make_host_trainer", make)
    run_dir = run(_cfg(tmp_path, "gate", "n_step=3", "learning_starts=null", "batch_size=2", "warmup_steps=0",
                       "total_env_steps=12", "eval_every=2", "checkpoint_every=12"))
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    updates = {int(r["env_steps"]): int(r["updates"]) for r in rows}
    assert updates[2] == updates[4] == 0 < updates[6] < updates[12]
    assert first == [(2, 2)]
    first.clear()
    run(_cfg(tmp_path, "gate32", "n_step=3", "num_envs=8", "learning_starts=null", "batch_size=32", "warmup_steps=0",
             "total_env_steps=96", "eval_every=1000", "checkpoint_every=1000"))
    assert first and first[0][1] == 32 and 32 <= first[0][0] < 32 + 8


@pytest.mark.parametrize("scan", [0, 4], ids=["step", "scan"])
def test_a_host_n_step_policy_acts_on_each_envs_current_obs(tmp_path, monkeypatch, scan):
    """With n_step > 1 a stored row's next_obs is the bootstrap obs of the start n − 1 steps back: the policy
    must act on each env's current obs all the same (it acted on that stale obs, the previous episode's final
    one after a reset, and on zeros while the window filled), in step-by-step and scan mode."""
    import jax

    import tqc_jax.host_loop as host_loop

    acted, truth = [], []

    def make(obs_size, action_size, agent, cfg):
        real_act = agent.act

        def act(params, obs, key=None, deterministic=False):
            if not deterministic:  # the training policy (evaluation acts deterministically)
                jax.debug.callback(lambda o: acted.append(np.asarray(o).copy()), obs, ordered=True)
            return real_act(params, obs, key, deterministic)
        return host_loop.make_host_trainer(obs_size, action_size, agent._replace(act=act), cfg)

    real_reset, real_step = GymVectorEnv.reset, GymVectorEnv.step

    def reset(self, *args, **kwargs):
        obs = real_reset(self, *args, **kwargs)
        if self.num_envs == 2:
            truth.append(np.asarray(obs).copy())
        return obs

    def step(self, action):
        out = real_step(self, action)
        if self.num_envs == 2:
            truth.append(np.asarray(out["next_obs"]).copy())
        return out

    monkeypatch.setattr("tqc_jax.run.make_host_trainer", make)
    monkeypatch.setattr(GymVectorEnv, "reset", reset)
    monkeypatch.setattr(GymVectorEnv, "step", step)
    run(_cfg(tmp_path, "obs", "n_step=3", "warmup_steps=0", "learning_starts=0", "batch_size=2", "eval_envs=3",
             "total_env_steps=40", "eval_every=1000", "checkpoint_every=1000", f"host_scan_steps={scan}"))
    # the first action is on the reset obs, each later one on the obs its previous step returned
    assert len(acted) >= 19 and all(np.array_equal(a, t) for a, t in zip(acted, truth))




def test_host_n_step_uses_each_lanes_own_gamma(tmp_path, monkeypatch):
    """With lanes of their own gamma (lane_hparams), each env row's n-step sums use its lane's."""
    import tqc_jax.host_loop as host_loop

    made = []
    real = host_loop.NStepPacker

    def spy(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(host_loop, "NStepPacker", spy)
    run(_cfg(tmp_path, "lanes", "n_step=2", "num_seeds=2", "+lane_hparams={gamma:[0.99,0.5]}", "total_env_steps=60",
             "warmup_steps=20", "learning_starts=20", "batch_size=8", "eval_every=60", "checkpoint_every=60"))
    np.testing.assert_allclose(made[0].gamma, [0.99, 0.99, 0.5, 0.5], rtol=1e-6)


def test_the_early_action_copy_changes_no_result(tmp_path, monkeypatch):
    """host_loop.ASYNC_ACTION_COPY only moves when the action's device→host copy is asked for: two runs of
    the same seed, with and without it, write the same episodes and end with the same policy, bit for bit."""
    from tqc_jax import host_loop, load_policy

    obs = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    outs = {}
    for on in (True, False):
        monkeypatch.setattr(host_loop, "ASYNC_ACTION_COPY", on)
        run_dir = run(_cfg(tmp_path, f"copy_{on}", "total_env_steps=160", "warmup_steps=40", "learning_starts=40",
                           "eval_every=1000", "checkpoint_every=1000"))
        episodes = [(r["episode"], r["return"]) for r in csv.DictReader((run_dir / "episodes.csv").open())]
        outs[on] = episodes, np.asarray(load_policy(run_dir)(obs))
    assert outs[True][0] == outs[False][0] and len(outs[True][0]) > 0
    assert np.array_equal(outs[True][1], outs[False][1])


def test_pin_main_thread_gives_the_caller_a_core_of_its_own():
    import os
    import threading

    from tqc_jax.host_loop import pin_main_thread, thread_affinities

    before = thread_affinities()
    cores = sorted(os.sched_getaffinity(0))
    try:
        if len(cores) < 2:
            with pytest.raises(ValueError, match="at least 2 usable cores"):
                pin_main_thread()
            return
        got = pin_main_thread()
        assert got == {"main": cores[0], "others": cores[1:]}
        assert os.sched_getaffinity(threading.get_native_id()) == {cores[0]}
        for tid, mask in thread_affinities().items():
            if tid != threading.get_native_id():
                assert mask == set(cores[1:])
    finally:
        for tid, mask in before.items():
            try:
                os.sched_setaffinity(tid, mask)
            except OSError:
                pass


def test_pin_thread_pins_during_the_run_and_restores_after(tmp_path, monkeypatch, capsys):
    """pin_thread=true pins the loop's thread while the loop runs (seen from inside the env step) and gives
    every thread its cores back after; "auto" does not pin on the CPU backend; other values are refused."""
    import os
    import threading

    from tqc_jax import host_loop
    from tqc_jax.host_loop import HostConfig, resolve_pin

    assert resolve_pin("auto") is False and resolve_pin(True) is True and resolve_pin(False) is False
    with pytest.raises(ValueError, match="pin_thread='yes' is invalid: must be auto, true or false"):
        HostConfig(pin_thread="yes")
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        pytest.skip("pinning needs 2 usable cores")
    seen = []
    real_step = GymVectorEnv.step

    def step(self, action):
        seen.append(os.sched_getaffinity(threading.get_native_id()))
        return real_step(self, action)

    monkeypatch.setattr(GymVectorEnv, "step", step)
    before = os.sched_getaffinity(threading.get_native_id())
    run(_cfg(tmp_path, "pin", "total_env_steps=40", "warmup_steps=40", "eval_every=1000", "checkpoint_every=1000",
             "pin_thread=true"))
    assert seen and all(s == {cores[0]} for s in seen)
    assert "pin_thread: the loop's thread on core" in capsys.readouterr().out
    assert os.sched_getaffinity(threading.get_native_id()) == before
    seen.clear()  # scan mode: the thread the program calls back on gets the loop's core too
    run(_cfg(tmp_path, "pin_scan", "total_env_steps=40", "warmup_steps=40", "eval_every=1000",
             "checkpoint_every=1000", "pin_thread=true", "host_scan_steps=8"))
    assert seen and all(s == {cores[0]} for s in seen)
    assert all(mask == before for mask in host_loop.thread_affinities().values())
    assert host_loop.resolve_pin("auto") is False  # this process's backend is the CPU


def _run_outputs(run_dir):
    from tqc_jax import load_policy

    episodes = [(r["episode"], r["env_steps"], r["return"], r["length"])
                for r in csv.DictReader((run_dir / "episodes.csv").open())]
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    return episodes, rows, np.asarray(load_policy(run_dir)(obs))


@pytest.mark.parametrize("extra", [
    (),
    ("batch_size=32", "batch_size_start=8", "batch_growth_updates=100", "batch_size_steps=3", "utd=1.5"),
    ("n_step=3", "max_episodes=30", "normalize_obs=true"),
    ("num_seeds=2", "lane_hparams={gamma:[0.99,0.9]}", "utd=0.5", "env.action_repeat=2", "n_step=3"),
], ids=["plain", "tqc_plus_schedule", "n_step_stop_rule", "lanes_action_repeat_n_step"])
def test_scan_mode_runs_the_same_steps_as_step_by_step(tmp_path, extra):
    """host_scan_steps=7 (7 vector steps per call, each env step called back from inside the program) against
    one call per vector step, same seed: the same episodes, counters and metrics rows, the same final policy.
    Chunks end early wherever step by step writes a row, checkpoints, stops or changes batch size. The lanes case
    also holds actions for 2 simulator steps (2 lanes of 2 envs each, each lane's own γ in its 3-step returns)."""
    base = ("total_env_steps=300", "warmup_steps=40", "learning_starts=40", "eval_every=100", "checkpoint_every=150")
    step_by_step = _run_outputs(run(_cfg(tmp_path, "steps", *base, *extra)))
    scanned = _run_outputs(run(_cfg(tmp_path, "scan", *base, *extra, "host_scan_steps=7")))
    assert scanned[0] == step_by_step[0] and len(scanned[0]) > 20
    if "env.action_repeat=2" in extra:  # TqcScripted's 3-step terminations and 5-step limits, in agent steps
        assert {length for *_, length in scanned[0]} == {"2", "3"}
    assert len(scanned[1]) == len(step_by_step[1]) >= 2
    for a, b in zip(step_by_step[1], scanned[1]):
        assert [a[k] for k in ("env_steps", "updates", "episodes", "batch_size")] == \
               [b[k] for k in ("env_steps", "updates", "episodes", "batch_size")]
        assert a.get("eval_return_mean") == b.get("eval_return_mean")
        np.testing.assert_allclose(float(b["critic_loss"]), float(a["critic_loss"]), rtol=1e-4)
    np.testing.assert_allclose(scanned[2], step_by_step[2], atol=1e-5)


def test_scan_mode_compiles_once_per_batch_size_and_raises_the_hosts_error(tmp_path, monkeypatch):
    import tqc_jax.host_loop as host_loop

    built = _capture_trainer(monkeypatch)
    run(_cfg(tmp_path, "sched", "total_env_steps=200", "warmup_steps=20", "eval_every=1000", "checkpoint_every=1000",
             "batch_size=32", "batch_size_start=8", "batch_growth_updates=150", "batch_size_steps=3",
             "host_scan_steps=16"))  # 50 updates a size: a 16-step chunk (32 updates) fits in each once learning
    programs = built["trainer"].scan_programs()
    assert sorted(programs) == [8, 16, 32] and set(programs.values()) == {1}

    real_step = GymVectorEnv.step
    from tqc_jax import load_policy
    from tqc_jax.checkpoint import latest

    kept = {}
    for k in (0, 16):  # the same failure step by step and in scan mode: the same last checkpoint is kept
        calls = {"n": 0}

        def failing(self, action):
            calls["n"] += 1
            if calls["n"] == 30:
                raise RuntimeError("the simulator broke at call 30")
            return real_step(self, action)

        monkeypatch.setattr(GymVectorEnv, "step", failing)
        with pytest.raises(RuntimeError, match="the simulator broke at call 30"):
            run(_cfg(tmp_path, f"broken{k}", "total_env_steps=200", "warmup_steps=20", "eval_every=1000",
                     "checkpoint_every=10", f"host_scan_steps={k}"))
        kept[k] = latest(tmp_path / f"broken{k}" / "checkpoints")[0]
        assert np.all(np.isfinite(np.asarray(load_policy(tmp_path / f"broken{k}")(np.zeros((1, 3), np.float32)))))
    assert kept[16] == kept[0] > 0
    with pytest.raises(ValueError, match="host_scan_steps=4 needs train_freq=1"):
        host_loop.HostConfig(host_scan_steps=4, train_freq=2)


def test_a_resume_from_an_interrupt_keeps_the_episodes_clock_running_forward(tmp_path, monkeypatch):
    """Episodes are written between metrics rows with the run's clock: an interrupt 30 slow vector steps after the
    first row saves that clock beside its checkpoint, and the resumed run's episodes go on from it. (From the last
    row's wall_s, as before, they would go back by the 30 steps' time.)"""
    import time

    from tqc_jax.checkpoint import latest
    from tqc_jax.run import interrupt_point, resume_config

    real_step = GymVectorEnv.step
    after_row = {"calls": 0}

    def slow_then_interrupted(self, action):
        if (tmp_path / "cut" / "metrics.csv").exists():
            after_row["calls"] += 1
            if after_row["calls"] == 30:
                raise KeyboardInterrupt
            time.sleep(0.02)
        return real_step(self, action)

    monkeypatch.setattr(GymVectorEnv, "step", slow_then_interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(_cfg(tmp_path, "cut", "total_env_steps=100000", "warmup_steps=20", "eval_every=100",
                 "checkpoint_every=100000"))
    monkeypatch.setattr(GymVectorEnv, "step", real_step)
    cut = tmp_path / "cut"
    before = [float(r["wall_s"]) for r in csv.DictReader((cut / "episodes.csv").open())]
    row_wall = float(list(csv.DictReader((cut / "metrics.csv").open()))[-1]["wall_s"])
    assert before[-1] > row_wall + 0.3  # episodes written after the row, 0.02 s a step apart
    step = latest(cut / "checkpoints")[0]
    assert interrupt_point(cut / "checkpoints" / f"step_{step}", step)["wall_s"] >= before[-1]
    run(resume_config(cut, [f"total_env_steps={step + 40}"]))
    wall = [float(r["wall_s"]) for r in csv.DictReader((cut / "episodes.csv").open())]
    assert len(wall) > len(before) and wall == sorted(wall)
    metrics_wall = [float(r["wall_s"]) for r in csv.DictReader((cut / "metrics.csv").open())]
    assert metrics_wall == sorted(metrics_wall) and metrics_wall[-1] >= before[-1]


@pytest.mark.parametrize("signalled", [False, True])
def test_a_non_finite_reward_stops_the_host_run_before_it_is_stored(tmp_path, monkeypatch, capsys, signalled):
    """The 30th vector step's reward of env 1 is NaN: the run stops at once, naming that step's env step and
    the quantity, before the row is stored; the last checkpoint kept is from before it and its policy loads.
    signalled: a Ctrl-C came in the same step; the fault is still the fault, not an interrupt to checkpoint."""
    import os
    import signal

    from tqc_jax import load_policy
    from tqc_jax.checkpoint import latest
    from tqc_jax.run import NonFiniteError

    real_step = GymVectorEnv.step
    seen = {"calls": 0, "valid": 0}

    def nan_reward(self, action):
        out = real_step(self, action)
        seen["calls"] += 1
        seen["valid"] += int(out["valid"].sum())  # env steps: the stored (valid) rows, 1 lane
        if seen["calls"] == 30:
            out["reward"] = out["reward"].copy()
            out["reward"][1] = np.nan
            if signalled:
                os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(GymVectorEnv, "step", nan_reward)
    with pytest.raises(NonFiniteError) as err:
        run(_cfg(tmp_path, "nan", "total_env_steps=200", "warmup_steps=20", "eval_every=1000", "checkpoint_every=10"))
    assert seen["calls"] == 30 and str(err.value) == f"non-finite reward at env step {seen['valid']}; the run stopped"
    assert "interrupt" not in capsys.readouterr().out
    step, path = latest(tmp_path / "nan" / "checkpoints")
    assert 0 < step < seen["valid"]
    assert np.all(np.isfinite(np.asarray(load_policy(tmp_path / "nan")(np.zeros((1, 3), np.float32)))))


@pytest.mark.parametrize("case", ["mid-run", "last-row", "stdout-gone", "fault"])
def test_an_eval_env_worker_ended_by_the_ctrl_c_stops_the_run_with_a_checkpoint(tmp_path, monkeypatch, capsys, case):
    """A terminal's Ctrl-C reaches the async env workers too. An eval worker idle in its pipe when the
    signal came has ended, and the next eval step's send fails with BrokenPipeError (gymnasium 1.4, found in
    CI): that is the interrupt. The run keeps that row without its evaluation (a sync run's evaluation ends
    before the loop reads the signal, and its row is written), checkpoints the step reached and stops as a
    Ctrl-C does, also where that row was the run's last (last-row) and where the same Ctrl-C ended the reader
    of its stdout, a `| tee` (stdout-gone). The same error with no interrupt asked for is a real failure and
    is raised as it is (fault)."""
    import os
    import signal

    import tqc_jax.host_loop as host_loop
    from tqc_jax.checkpoint import latest

    class Gone:  # a stdout whose reader has ended
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            raise BrokenPipeError(32, "Broken pipe")

    real_evaluate, evaluations = host_loop.evaluate, []

    def evaluate(trainer, eval_env, agent_state, stats, seed, where=""):
        evaluations.append(seed)

        class EndedWorkers:  # the second evaluation's third step finds the workers gone
            num_envs = eval_env.num_envs
            calls = 0

            def reset(self, seed):
                return eval_env.reset(seed=seed)

            def step(self, action):
                self.calls += 1
                if len(evaluations) == 2 and self.calls == 3:
                    if case != "fault":
                        os.kill(os.getpid(), signal.SIGINT)  # the Ctrl-C the main process got with its workers
                    if case == "stdout-gone":
                        monkeypatch.setattr(sys, "stdout", Gone())
                    raise BrokenPipeError(32, "Broken pipe")
                return eval_env.step(action)

        return real_evaluate(trainer, EndedWorkers(), agent_state, stats, seed)

    monkeypatch.setattr(host_loop, "evaluate", evaluate)
    cfg = _cfg(tmp_path, "ctrl_c", f"total_env_steps={200 if case == 'last-row' else 400}", "warmup_steps=20",
               "batch_size=16", "eval_every=100", "checkpoint_every=1000")
    before = signal.getsignal(signal.SIGINT)  # Python's default; SIG_IGN where the suite runs as a background job
    with pytest.raises(BrokenPipeError if case == "fault" else KeyboardInterrupt):
        run(cfg)
    monkeypatch.undo()  # stdout back
    assert len(evaluations) == 2 and signal.getsignal(signal.SIGINT) is before  # the run's handler is gone
    found = latest(tmp_path / "ctrl_c" / "checkpoints")
    if case == "fault":
        assert found is None  # no periodic checkpoint was due, and a failure is no interrupt
        return
    from tqc_jax.host_loop import reset_seeds

    def taken_at(seeds):  # the env step an evaluation's seeds are drawn for: reset_seeds(seed, 1, env step, n)
        return next(e for e in range(1000) if reset_seeds(cfg.seed, 1, e, len(seeds)) == seeds)

    assert found[0] == taken_at(evaluations[1])  # the second evaluation's env step
    if case != "stdout-gone":
        assert f"interrupted at env step {found[0]}: checkpoint" in capsys.readouterr().out
    rows = list(csv.DictReader((tmp_path / "ctrl_c" / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [taken_at(evaluations[0]), found[0]]
    assert rows[0]["eval_return_mean"] != "" and rows[1]["eval_return_mean"] == "" and rows[1]["critic_loss"] != ""


def test_a_finished_host_run_resumed_unchanged_is_accepted_past_a_multiple_of_num_envs(tmp_path):
    """A host run's env_steps is the least lane's stored rows, so where envs reset its last vector step can end
    off a multiple of num_envs, past total_env_steps by up to num_envs - 1: LunarLander's 4 envs (seeded) end at
    307 for a budget of 304, which is past 304 rounded up to a multiple of 4. A resume with the same budget is a
    finished run continued, not a budget below its checkpoint."""
    from hydra import compose, initialize_config_dir

    from tqc_jax.checkpoint import latest
    from tqc_jax.run import resume_config

    run_dir = tmp_path / "ll"
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base=None):
        cfg = compose("config", overrides=[
            "env=gym", "env.id=LunarLanderContinuous-v3", "num_envs=4", "total_env_steps=304", "warmup_steps=1000",
            "learning_starts=null", "batch_size=32", "buffer_capacity=1000", "algo.n_critics=2", "algo.n_quantiles=5",
            "algo.critic_hidden=[16,16]", "algo.actor_hidden=[16,16]", "eval_every=10000", "checkpoint_every=10000",
            "eval_envs=1", "env.episode_length=150", "progress=false", "compilation_cache=null", f"run_dir={run_dir}"])
    run(cfg)
    step = latest(run_dir / "checkpoints")[0]
    assert 304 < step < 304 + 4 and step > -(-304 // 4) * 4  # the case itself: past the rounded-up budget
    rows = (run_dir / "episodes.csv").read_text()
    run(resume_config(run_dir, []))
    assert latest(run_dir / "checkpoints")[0] == step and (run_dir / "episodes.csv").read_text() == rows


def test_a_reward_scale_that_overflows_float32_stops_the_host_run_at_its_first_step(tmp_path):
    """The reward checked is the one stored, times reward_scale in float32: the scripted env's rewards of 1 times
    1e39 are inf there, so the first vector step (2 envs: env step 2) stops the run."""
    from tqc_jax.run import NonFiniteError

    with pytest.raises(NonFiniteError, match=r"^non-finite reward at env step 2; the run stopped$"):
        run(_cfg(tmp_path, "big", "reward_scale=1e39", "total_env_steps=200", "warmup_steps=20"))


def test_host_scan_steps_auto_picks_scan_mode_only_where_it_was_measured_faster(monkeypatch):
    """auto: 100 steps a call on a GPU/TPU backend at one env, one lane and train_freq 1; step by step (0) at
    more envs or lanes, with train_freq > 1, and on the CPU backend; an integer is kept as given."""
    from tqc_jax import host_loop

    assert host_loop.HostConfig().host_scan_steps == 0  # this suite runs on the CPU backend
    monkeypatch.setattr(host_loop.jax, "default_backend", lambda: "gpu")
    assert host_loop.HostConfig().host_scan_steps == host_loop.AUTO_SCAN_STEPS == 100
    assert host_loop.HostConfig(num_envs=16).host_scan_steps == 0
    assert host_loop.HostConfig(num_seeds=2).host_scan_steps == 0
    assert host_loop.HostConfig(train_freq=4).host_scan_steps == 0  # scan mode would refuse train_freq 4
    assert host_loop.HostConfig(host_scan_steps=0).host_scan_steps == 0
    assert host_loop.HostConfig(num_envs=16, host_scan_steps=8).host_scan_steps == 8
    with pytest.raises(ValueError, match="host_scan_steps='always' is invalid: must be auto or an integer >= 0"):
        host_loop.HostConfig(host_scan_steps="always")


def test_scan_mode_runs_no_chunk_that_a_row_would_cut_short(tmp_path, monkeypatch):
    """A chunk cut short (a metrics row, checkpoint or the end falling due inside it) would still compute
    its remaining steps' updates and drop them. Where a whole chunk does not fit before the next such
    point, the loop goes step by step: every chunk after learning starts is all learning steps, and the
    steps before a row run as single calls. (Before this, at 16 envs on the CPU, eval rows every 19
    vector steps and 100-step chunks made the loop 5x slower than step by step.)"""
    import tqc_jax.host_loop as host_loop

    calls = {"scan": [], "learn": [], "step": 0}
    real = host_loop.make_host_trainer

    def spy(*args, **kwargs):
        trainer = real(*args, **kwargs)

        def scan(carry, action, batch_size, callback):
            active, learn = [], []  # each step's active and learn flags, as the host part hands them over

            def host_part(a):
                rows, flags = callback(a)
                active.append(int(flags[0]))
                learn.append(int(flags[1]))
                return rows, flags

            out = trainer.scan(carry, action, batch_size, host_part)
            calls["scan"].append(active)
            calls["learn"].append(learn)
            return out

        def step(*a, **k):
            calls["step"] += 1
            return trainer.step(*a, **k)

        return trainer._replace(scan=scan, step=step)

    monkeypatch.setattr("tqc_jax.run.make_host_trainer", spy)
    # 2 envs: a row every 100 env steps is every 50 or more vector steps (a reset step stores nothing)
    run(_cfg(tmp_path, "fit", "total_env_steps=300", "warmup_steps=40", "learning_starts=40", "eval_every=100",
             "checkpoint_every=1000", "host_scan_steps=7"))
    assert len(calls["scan"]) >= 18 and all(c == [1] * 7 for c in calls["scan"])  # no chunk has a no-op step
    # no chunk before learning starts at env step 40 (20+ vector steps, the store-only program): each chunk
    # keeps some updates (utd 1 at 2 envs: an update call every vector step or two once learning)
    assert all(sum(c) >= 3 for c in calls["learn"])
    assert calls["step"] >= 20 + 3  # those steps, and the steps before each row that a chunk would have overrun
    rows = list(csv.DictReader((tmp_path / "fit" / "metrics.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [100, 200, 300]


def test_a_resume_without_the_buffer_refills_it_before_updating(tmp_path):
    """checkpoint_buffer=false: the resumed run collects `resume_refill_steps` env steps (null: as many as the
    buffer held, the checkpoint's 300) into its emptied buffer before the next update, instead of updating at once
    from its first transitions."""
    import shutil

    from tqc_jax.run import resume_config

    common = ["warmup_steps=100", "learning_starts=100", "eval_every=50", "checkpoint_every=300",
              "checkpoint_buffer=false"]
    first = run(_cfg(tmp_path, "nb", "total_env_steps=300", *common))
    at_checkpoint = int(list(csv.DictReader((first / "metrics.csv").open()))[-1]["updates"])
    assert at_checkpoint > 0
    for refill in ("150", "null", "0"):
        copy = tmp_path / f"nb_{refill}"
        shutil.copytree(first, copy)
        run(resume_config(copy, ["total_env_steps=800", f"resume_refill_steps={refill}"]))
        rows = [(int(r["env_steps"]), int(r["updates"])) for r in csv.DictReader((copy / "metrics.csv").open())]
        after = [(s, u) for s, u in rows if s > 300]
        still = {"150": 450, "null": 600, "0": 300}[refill]  # the checkpoint's step + the refill
        assert all(u == at_checkpoint for s, u in after if s < still) and after[-1][1] > at_checkpoint, rows
        assert any(s < still for s, _ in after) == (refill != "0")  # rows fell inside the refill
        if refill == "0":  # the old behaviour: updates from the first rows on
            assert after[0][1] > at_checkpoint
    with pytest.raises(ValueError, match=r"resume_refill_steps=-1 is invalid: must be null .* or an integer >= 0"):
        run(resume_config(first, ["total_env_steps=600", "resume_refill_steps=-1"]))
    assert not list(first.glob("config_before_step_*.yaml"))  # refused before its overrides were recorded


class NanOnSeededReset(gym.Env):
    """Observations of 1, except NaN from a reset given a seed (the host loop's explicit reset at the start)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.full(3, np.nan if seed is not None else 1.0, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.ones(3, np.float32), 1.0, False, self.t >= 5, {}


gym.register("TqcNanOnSeededReset-v0", entry_point=NanOnSeededReset)


def test_a_non_finite_reset_observation_stops_the_run_before_it_is_stored(tmp_path):
    """The explicit reset's observation is checked as every step's is: it would be the first rows' obs and the
    normaliser's first sample, and the run would finish with NaN in its checkpoints."""
    from tqc_jax.run import NonFiniteError

    with pytest.raises(NonFiniteError, match=r"^non-finite observation from the reset at env step 0; the run stopped$"):
        run(_cfg(tmp_path, "nanreset", "env.id=TqcNanOnSeededReset-v0", "env.episode_length=5", "normalize_obs=true",
                 "total_env_steps=40", "warmup_steps=40", "learning_starts=40", "checkpoint_every=20"))
    assert not (tmp_path / "nanreset" / "checkpoints").exists() or not any((tmp_path / "nanreset" / "checkpoints").iterdir())


def _evaluate_fresh_policy(tmp_path, name: str, env_id: str) -> dict:
    """`host_loop.evaluate` of a fresh policy on 2 eval envs of `env_id` (5-step episodes) reset with seeds 1 and 2,
    the eval envs closed afterwards whatever it raises."""
    from omegaconf import OmegaConf

    from tqc_jax.host_loop import evaluate
    from tqc_jax.run import build, close_envs, initial_key

    cfg = OmegaConf.to_container(_cfg(tmp_path, name, f"env.id={env_id}", "env.episode_length=5"), resolve=True)
    trainer, host_cfg, _ = build(cfg, train_env=False)
    try:
        state = trainer.init(initial_key(host_cfg))
        return evaluate(trainer, trainer.eval_env, state.agent, state.obs_stats, [1, 2])
    finally:
        close_envs(trainer)


def test_a_non_finite_reset_observation_of_the_eval_env_stops_the_evaluation_by_name(tmp_path):
    """The eval env's reset is checked as the training env's is; before, its NaN observation went to the policy and
    the evaluation's returns were whatever the NaN actions gave."""
    from tqc_jax.run import NonFiniteError

    with pytest.raises(NonFiniteError, match=r"^non-finite observation from the eval env's reset \(eval envs "
                                             r"\[0, 1\] of 2\); the evaluation stopped$"):
        _evaluate_fresh_policy(tmp_path, "nan_eval", "TqcNanOnSeededReset-v0")


class NanAtStep(gym.Env):
    """Observations of 1 and rewards of 1; at step 2 of an episode the observation is NaN (`reward=True`: the
    reward instead)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, reward=False, at=2):
        self.reward, self.at = reward, at

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.ones(3, np.float32), {}

    def step(self, action):
        self.t += 1
        nan = self.t == self.at
        obs = np.full(3, np.nan if nan and not self.reward else 1.0, np.float32)
        return obs, np.nan if nan and self.reward else 1.0, False, self.t >= 5, {}


gym.register("TqcNanAtStep-v0", entry_point=NanAtStep)
gym.register("TqcNanRewardAtStep-v0", entry_point=NanAtStep, kwargs=dict(reward=True))
gym.register("TqcNeverNan-v0", entry_point=NanAtStep, kwargs=dict(at=-1))


@pytest.mark.parametrize("reward", [False, True])
def test_a_non_finite_step_of_the_eval_env_stops_the_evaluation_by_name(tmp_path, reward):
    """A NaN observation or reward in an eval env's episode stops the evaluation naming its step and envs; before,
    the observation went to the policy and the reward into the return."""
    from tqc_jax.run import NonFiniteError

    with pytest.raises(NonFiniteError, match=r"^non-finite observation or reward from the eval env at its episode step 2 "
                                             r"\(eval envs \[0, 1\] of 2\); the evaluation stopped$"):
        _evaluate_fresh_policy(tmp_path, "nan_eval_step", "TqcNanRewardAtStep-v0" if reward else "TqcNanAtStep-v0")


class NanAfterFirstEpisode(gym.Env):
    """The env reset with seed 1 has 1-step episodes whose later (auto-reset) episodes go NaN at their step 2 and
    reset NaN; any other has finite 5-step episodes of reward 1."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    short = False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.short, self.later = seed == 1, False
        else:
            self.later = True
        self.t = 0
        return np.full(3, np.nan if self.short and self.later else 1.0, np.float32), {}

    def step(self, action):
        self.t += 1
        nan = self.short and self.later and self.t == 2
        return np.full(3, np.nan if nan else 1.0, np.float32), np.nan if nan else 1.0, False, \
            self.t >= (1 if self.short and not self.later else 5), {}


gym.register("TqcNanAfterFirstEpisode-v0", entry_point=NanAfterFirstEpisode)


def test_an_eval_env_going_non_finite_after_its_first_episode_is_not_refused(tmp_path):
    """Only each eval env's first episode counts: env 0's auto-reset and its second episode are NaN while env 1's
    first episode runs, and the evaluation still ends with the first episodes' statistics."""
    out = _evaluate_fresh_policy(tmp_path, "nan_later", "TqcNanAfterFirstEpisode-v0")
    assert (out["eval_return_min"], out["eval_return_max"], out["eval_length_min"], out["eval_length_max"]) == \
        (1.0, 5.0, 1.0, 5.0)


def test_a_non_finite_eval_step_stops_a_lanes_run_naming_its_step_and_lane(tmp_path, monkeypatch):
    """In a run the message names the evaluation's env step and, with lanes, the lane's seed; its row is written
    without the evaluation. The training envs never go NaN, the eval envs (made first) at step 2 of an episode."""
    from envs import gym_envs
    from tqc_jax.run import NonFiniteError

    real, made = gym_envs.make_gym, []

    def make_gym(name, num_envs, **kw):
        made.append(num_envs)
        return real(name, num_envs, **dict(kw, id="TqcNanAtStep-v0") if len(made) == 1 else kw)

    monkeypatch.setattr(gym_envs, "make_gym", make_gym)
    with pytest.raises(NonFiniteError, match=r"^non-finite observation or reward from the eval env at its episode "
                                             r"step 2 in the evaluation at env step 16 of the lane of seed 0 \(eval "
                                             r"envs \[0, 1\] of 2\); the evaluation stopped$"):
        run(_cfg(tmp_path, "nan_lanes", "env.id=TqcNeverNan-v0", "env.episode_length=5", "num_seeds=2",
                 "total_env_steps=40", "warmup_steps=40", "learning_starts=40", "eval_every=16", "checkpoint_every=16"))
    rows = list(csv.DictReader((tmp_path / "nan_lanes" / "metrics.csv").open()))
    assert int(rows[-1]["env_steps"]) == 16 and rows[-1].get("eval_return_mean") in (None, "", "nan")


def test_an_id_without_a_time_limit_is_said_at_start(tmp_path, capsys):
    """An evaluation runs each eval env's episode to its end, which an env with no time limit may never reach."""
    run(_cfg(tmp_path, "nolimit", "env.id=TqcSeededReturns-v0", "total_env_steps=8", "eval_every=100",
             "checkpoint_every=100"))
    assert "note: env.id='TqcSeededReturns-v0' has no time limit" in capsys.readouterr().out
    run(_cfg(tmp_path, "limit", "env.id=TqcSeededReturns-v0", "env.episode_length=50", "total_env_steps=8",
             "eval_every=100", "checkpoint_every=100"))
    assert "has no time limit" not in capsys.readouterr().out


class SeededReturns(gym.Env):
    """Two-step episodes returning 10 or 0 by episode: an env first reset with an even seed (seed 0's run) returns 0
    for its first 25 episodes, then 10; with an odd one (seed 1's) 10 for its first 12, then 0 (it solves at once,
    then falls back)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.lane, self.episode = seed % 2, 0
        self.episode, self.t = self.episode + 1, 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        good = self.episode > 25 if self.lane == 0 else self.episode <= 12
        return np.full(3, self.t, np.float32), 5.0 if good else 0.0, False, self.t >= 2, {}


gym.register("TqcSeededReturns-v0", entry_point=SeededReturns)


def test_lanes_stop_once_each_has_solved_and_the_last_10_column_waits_for_10_episodes(tmp_path, capsys):
    """solved_return with lanes: each lane counts as stopped from the episode its own run would have stopped at
    (its last-10 mean reaching X), even where its later episodes fall back; the run stops once every lane has.
    Lane 1 solves at its episode 10 and falls back from 13; lane 0 reaches a last-10 mean of 5 at its episode 30,
    when lane 1's last 10 are all 0 (a rule needing both at once would never stop)."""
    from tqc_jax.host_loop import reset_seeds

    assert [reset_seeds(s, 0, 0, 1)[0] % 2 for s in (0, 1)] == [0, 1]  # each lane's first reset seed: its parity
    run_dir = run(_cfg(tmp_path, "solved", "env.id=TqcSeededReturns-v0", "num_envs=1", "num_seeds=2", "seed=0",
                       "solved_return=5", "total_env_steps=100000", "warmup_steps=100000", "learning_starts=100000",
                       "eval_every=100000", "checkpoint_every=100000"))
    rows = list(csv.DictReader((run_dir / "episodes.csv").open()))
    per_lane = {s: [r for r in rows if int(r["seed"]) == s] for s in (0, 1)}
    assert len(per_lane[0]) == len(per_lane[1]) == 30  # the same episode lengths: the lanes keep in step
    assert "stopped at 60 episodes" in capsys.readouterr().out
    for lane in per_lane.values():
        assert [r["return_mean_last_10"] for r in lane[:9]] == [""] * 9  # fewer than 10 episodes: no mean yet
        returns = [float(r["return"]) for r in lane]
        for k in range(9, 30):
            assert float(lane[k]["return_mean_last_10"]) == pytest.approx(np.mean(returns[k - 9:k + 1]))
