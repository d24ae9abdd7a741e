"""Gymnasium environments on the host, through gymnasium's vector API, for `tqc_jax.host_loop`.

`GymVectorEnv` wraps `gymnasium.make_vec` (sync or async) in gymnasium 1.x's default next-step
auto-reset mode and hands the host loop exactly what a replay buffer needs:
  - actions come in [-1, 1] (the actor's tanh range) and are mapped linearly onto the env's Box;
  - `step` returns, per env, the transition's next observation, reward, `terminated` (no
    bootstrap) and `truncated` (time limit: bootstrap), and `valid`: False for the step right after
    an episode ended, which in next-step mode is a reset step (the action is ignored, the
    observation returned is the new episode's first) and must not be stored as a transition;
  - per-episode returns and lengths of the episodes that ended in this step.

Named presets: `bipedal_walker`, `bipedal_walker_hardcore` and the MuJoCo v5 tasks of the TQC paper
(`humanoid_v5`, `walker2d_v5`, `halfcheetah_v5`, `ant_v5`, `hopper_v5`), plus `gym` for any id.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

from envs.core import count, unknown_options

GYM_PRESETS: dict[str, tuple[str, dict[str, Any]]] = {
    "bipedal_walker": ("BipedalWalker-v3", {}),
    "bipedal_walker_hardcore": ("BipedalWalkerHardcore-v3", {}),  # hardcore terrain, 2,000-step limit (v3's: 1,600)
    "humanoid_v5": ("Humanoid-v5", {}),
    "walker2d_v5": ("Walker2d-v5", {}),
    "halfcheetah_v5": ("HalfCheetah-v5", {}),
    "ant_v5": ("Ant-v5", {}),
    "hopper_v5": ("Hopper-v5", {}),
    "pendulum_v1": ("Pendulum-v1", {}),  # configs/env/pendulum_v1.yaml: the host loop's quick check
}
VECTORIZATION = ("sync", "async")


def is_gym(name: str) -> bool:
    """A host (gymnasium) environment name: `gym` or one of the presets."""
    return name == "gym" or name in GYM_PRESETS


def _gymnasium():
    try:
        import gymnasium
    except ImportError as err:
        raise ImportError(f"gymnasium environments need gymnasium: pip install -e '.[train]' ({err})") from err
    _box2d_without_pygame()
    return gymnasium


def _box2d_without_pygame() -> None:
    """Let BipedalWalker and LunarLander build where pygame is missing (a headless server, a wheel set without it).

    gymnasium 1.4's `gymnasium.envs.box2d/__init__.py` imports `car_racing`, which raises at import when pygame is
    absent, so `gymnasium.make("BipedalWalker-v3")` fails although the walker itself needs pygame only to render.
    Where that import fails for pygame, the package is registered without running its `__init__`: the entry points
    (`gymnasium.envs.box2d.bipedal_walker:...`) then import their own modules, and rendering still asks for pygame.
    """
    import importlib
    import importlib.util
    import sys

    name = "gymnasium.envs.box2d"
    if name in sys.modules:
        return
    try:
        importlib.import_module(name)
        return
    except Exception as err:  # ImportError, or gymnasium's DependencyNotInstalled (not an ImportError)
        if "pygame" not in str(err):
            return  # Box2D itself is missing: gymnasium.make says so when a box2d id is asked for
    spec = importlib.util.find_spec(name)
    if spec is None:
        return
    sys.modules[name] = importlib.util.module_from_spec(spec)


def resolve(name: str, id: str | None = None, **kwargs: Any) -> tuple[str, dict[str, Any]]:
    """(gymnasium id, make kwargs) of a preset name, or of `gym` with `id=...`."""
    if name == "gym":
        if not id:
            raise ValueError("env=gym needs env.id=<a registered gymnasium id>, e.g. env.id=BipedalWalker-v3")
        return id, dict(kwargs)
    if name not in GYM_PRESETS:
        raise ValueError(f"env={name!r} is not a gymnasium preset: valid are gym, {', '.join(sorted(GYM_PRESETS))}")
    gym_id, preset_kwargs = GYM_PRESETS[name]
    if id is not None and id != gym_id:
        raise ValueError(f"env={name} is {gym_id}; env.id={id!r} contradicts it (use env=gym env.id={id})")
    return gym_id, {**preset_kwargs, **kwargs}


# BipedalWalker's reward on the step it falls (and LunarLander's on a crash), replacing that step's shaping reward
FALL_PENALTY = -100.0


class GymVectorEnv:
    """`num_envs` copies of a gymnasium env, next-step auto-reset, actions in [-1, 1].

    `fall_reward` (env.fall_reward; None: off): the reward the loop stores for a terminating step whose reward is
    exactly FALL_PENALTY (-100: BipedalWalker's fall), e.g. -10 to make falling less feared while the walker
    explores (a shaping some BipedalWalker solutions use; the TQC+ source did not). Only the training reward
    changes: `episode_returns` (episodes.csv, the progress bar, every evaluation) stay the env's own, and a
    terminating step with another reward (the walker reaching the end) or a -100 that does not terminate keeps its
    reward.

    `action_repeat` (env.action_repeat; default 1): each action is held for that many simulator steps (a frame skip,
    as the on-device envs' EpisodeWrapper does), their rewards summed into one transition; a termination or a
    time limit in an early sub-step ends the agent step there, with that sub-step's observation. The time limit
    (`episode_length`, else the id's max_episode_steps) stays in simulator steps, so an episode lasts at most
    ceil(limit / action_repeat) agent steps; every count the loop keeps (env steps, episode lengths, the update
    ratio) is in agent steps, i.e. transitions, as on device. With `fall_reward`, a fall is an agent step that
    terminates on a simulator step of reward exactly FALL_PENALTY; only that sub-step's -100 is replaced."""

    is_host = True

    def __init__(self, env_id: str, num_envs: int, vectorization: str = "sync", episode_length: int | None = None,
                 seed: int = 0, fall_reward: float | None = None, action_repeat: int = 1, **make_kwargs: Any):
        gym = _gymnasium()
        num_envs = count("num_envs", num_envs)
        episode_length, self.fall_reward, self.action_repeat = check_options(vectorization, episode_length,
                                                                             fall_reward, action_repeat)
        if "max_episode_steps" in make_kwargs:  # gymnasium.make's own limit, which `time_limit` would not know
            raise ValueError(f"env.max_episode_steps={make_kwargs['max_episode_steps']!r} is not an option here: "
                             "the time limit is env.episode_length (null keeps the id's own)")
        if env_id not in gym.registry:
            close = [k for k in gym.registry if k.split("-")[0].lower() == env_id.split("-")[0].lower()]
            raise ValueError(f"env.id={env_id!r} is not a registered gymnasium id"
                             + (f"; did you mean {', '.join(close)}?" if close else ""))
        kwargs = dict(make_kwargs)
        if episode_length is not None:
            kwargs["max_episode_steps"] = episode_length
        # the simulator steps an episode may last (None: the id sets no limit)
        self.time_limit = episode_length if episode_length is not None else gym.registry[env_id].max_episode_steps
        mode = gym.vector.AutoresetMode.NEXT_STEP
        wrappers = [_action_repeat(gym, self.action_repeat)] if self.action_repeat > 1 else None
        try:
            self.env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=vectorization,
                                    vector_kwargs={"autoreset_mode": mode}, wrappers=wrappers, **kwargs)
        except TypeError as err:  # an `env.` option the simulator's constructor does not take
            if not make_kwargs or "argument" not in str(err):
                raise
            raise ValueError(f"env options {unknown_options(err, make_kwargs)} are not settings of env.id={env_id!r} "
                             f"(env options are passed to gymnasium.make): {err}") from err
        try:
            self._check_spaces(gym, env_id)
        except BaseException:  # a refused env leaves no simulator (an async vector env's worker processes) behind
            self.env.close()
            raise
        space, obs_space = self.env.single_action_space, self.env.single_observation_space
        self.env_id, self.num_envs, self.seed = env_id, num_envs, seed
        self.observation_size, self.action_size = int(obs_space.shape[0]), int(space.shape[0])
        self._low, self._high = space.low.astype(np.float64), space.high.astype(np.float64)
        self._space_low, self._space_high, self._action_dtype = space.low, space.high, space.dtype
        self._ended = np.zeros(num_envs, bool)  # the previous step ended these envs: this step resets them
        self._return = np.zeros(num_envs)
        self._length = np.zeros(num_envs, np.int64)

    def _check_spaces(self, gym, env_id: str) -> None:
        """Refuse what TQC cannot drive, and a vector env that does not auto-reset as `step` assumes."""
        space = self.env.single_action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"env.id={env_id!r} has action space {space}: TQC needs a 1-D continuous Box")
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise ValueError(f"env.id={env_id!r} has an unbounded action space {space}: bounds are needed")
        obs_space = self.env.single_observation_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ValueError(f"env.id={env_id!r} has observation space {obs_space}: a 1-D Box is needed")
        mode = self.env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode != gym.vector.AutoresetMode.NEXT_STEP:
            raise ValueError(f"env.id={env_id!r} made a vector env in autoreset mode {getattr(mode, 'value', mode)}: "
                             "the host loop reads next-step auto-reset (its reset steps are not stored)")

    def scale_action(self, action: np.ndarray) -> np.ndarray:
        """[-1, 1] → [low, high], clipped to the Box in its own dtype (a float32 rounding of a float64 bound can
        lie outside it)."""
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        mapped = (self._low + (action + 1.0) * 0.5 * (self._high - self._low)).astype(self._action_dtype)
        return np.clip(mapped, self._space_low, self._space_high)

    def reset(self, seed: int | None = None) -> np.ndarray:
        obs, _ = self.env.reset(seed=self.seed if seed is None else seed)
        self._ended[:] = False
        self._return[:] = 0.0
        self._length[:] = 0
        return np.asarray(obs, np.float32)

    def step(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """One vector step. `next_obs[i]` is the true next obs of env i's transition where `valid[i]`;
        where not valid, env i was resetting and `next_obs[i]` is the first obs of its new episode. `reward` is
        the reward to store (float32, fall_reward's where it applies); `env_reward` the env's own (float64, summed
        over an action's sub-steps) and `last_reward` its last simulator step's own (a fall's -100)."""
        obs, reward, terminated, truncated, info = self.env.step(self.scale_action(action))
        valid = ~self._ended
        terminated = np.asarray(terminated, bool) & valid
        truncated = np.asarray(truncated, bool) & valid
        ended = terminated | truncated
        reward = np.asarray(reward, np.float64)
        self._return += np.where(valid, reward, 0.0)  # the env's own return, whatever the training reward
        self._length += valid
        env_reward = reward
        # the last simulator step's own reward (with action_repeat, the last of the summed sub-steps': a fall's -100)
        last = reward if self.action_repeat == 1 else np.asarray(info.get("last_reward", reward), np.float64)
        if self.fall_reward is not None:  # a fall's penalty replaced in the reward the loop stores, not in the return
            reward = np.where(terminated & (last == FALL_PENALTY), reward - last + self.fall_reward, reward)
        out = dict(next_obs=np.asarray(obs, np.float32), reward=reward.astype(np.float32), terminated=terminated,
                   truncated=truncated, valid=valid, episode_returns=self._return[ended].copy(),
                   episode_lengths=self._length[ended].copy(), env_reward=env_reward, last_reward=last)
        self._return[ended] = 0.0
        self._length[ended] = 0
        self._ended = ended
        return out

    def close(self) -> None:
        self.env.close()


def check_options(vectorization: Any = "sync", episode_length: Any = None, fall_reward: Any = None,
                  action_repeat: Any = 1) -> tuple[int | None, float | None, int]:
    """The loop's own env options checked as GymVectorEnv checks them, without making an env (a sweep's
    pre-check): an error naming the field, the value and what is allowed; else (episode_length, fall_reward,
    action_repeat) as plain Python values."""
    if vectorization not in VECTORIZATION:
        raise ValueError(f"env.vectorization={vectorization!r} is invalid: must be one of {VECTORIZATION}")
    try:
        episode_length = None if episode_length is None else count("env.episode_length", episode_length)
    except ValueError as err:
        raise ValueError(f"{err} or null (null keeps the id's own time limit)") from None
    if fall_reward is not None and (isinstance(fall_reward, bool) or not isinstance(fall_reward, numbers.Real)
                                    or not math.isfinite(fall_reward)):
        raise ValueError(f"env.fall_reward={fall_reward!r} is invalid: must be a finite number, or null for the "
                         f"env's own {FALL_PENALTY:g}")
    fall_reward = None if fall_reward is None else float(fall_reward)
    return episode_length, fall_reward, count("env.action_repeat", action_repeat)


def _action_repeat(gym, repeat: int):
    """A gymnasium wrapper factory for `make_vec(wrappers=...)`: each action held for `repeat` simulator steps
    (GymVectorEnv's `action_repeat`). info["last_reward"] is the last sub-step's own reward (a fall's -100)."""

    class ActionRepeat(gym.Wrapper):
        def step(self, action):
            total = 0.0
            for _ in range(repeat):
                obs, reward, terminated, truncated, info = self.env.step(action)
                total += float(reward)
                if terminated or truncated:  # the episode ends in this sub-step: the agent step ends with it
                    break
            return obs, total, terminated, truncated, {**info, "last_reward": float(reward)}

    return ActionRepeat


def time_limit(name: str, id: str | None = None, episode_length: Any = None, action_repeat: Any = 1,
               **kwargs: Any) -> int | None:
    """How many agent steps an episode of `make_gym(name, id=id, episode_length=..., action_repeat=...)` may last,
    read without making the env (a sweep's pre-check): ceil(limit / action_repeat), the limit being
    `episode_length` where it is a positive integer, else the id's registered `max_episode_steps`; None where that
    is unknown here (the id sets no limit; an id, episode_length or action_repeat that `make_gym` refuses itself;
    gymnasium not installed). Other options are ignored."""
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, numbers.Integral) or action_repeat < 1:
        return None
    if isinstance(episode_length, numbers.Integral) and not isinstance(episode_length, bool) and episode_length > 0:
        return -(-int(episode_length) // int(action_repeat))
    if episode_length is not None:
        return None
    try:
        gym_id, _ = resolve(name, id)
        limit = _gymnasium().registry[gym_id].max_episode_steps
    except (ImportError, KeyError, ValueError):
        return None
    return None if limit is None else -(-int(limit) // int(action_repeat))


def make_gym(name: str, num_envs: int, id: str | None = None, vectorization: str = "sync",
             episode_length: int | None = None, seed: int = 0, backend: str | None = None,
             action_repeat: int = 1, **kwargs: Any) -> GymVectorEnv:
    if backend is not None:
        raise ValueError(f"env.backend={backend!r} is invalid for gymnasium environments: must be null")
    gym_id, make_kwargs = resolve(name, id, **kwargs)
    return GymVectorEnv(gym_id, num_envs, vectorization, episode_length, seed, action_repeat=action_repeat,
                        **make_kwargs)
