"""The on-device training loop: one jitted, donated iteration = env scan + buffer add + update scan.

Per iteration: `unroll_length` vector steps of `num_envs` environments (policy → step → transition),
ONE ring-buffer write of all of them, ONE buffer sample of (updates, batch), and a `lax.scan` of
`update_fn`. The host only reads the metrics between iterations. Observations are stored raw and
normalised with the running statistics when they are used, so the statistics can keep moving.
`split_iteration` runs the same iteration as two donated programs, env steps then updates, so that
their compiles can run side by side.
"""

from __future__ import annotations

import dataclasses
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tqc_jax import buffer
from tqc_jax.agent import Agent, AgentState, Transition, mean_metrics
from tqc_jax.buffer import BufferState
from tqc_jax.config import _check_int


AUTO_SCAN_UNROLL = 4  # the update scan's unroll that scan_unroll=auto picks on a GPU/TPU backend


def resolve_scan_unroll(setting: Any) -> Any:
    """`scan_unroll=auto`: 4 on a GPU/TPU backend, where unrolling the update scan was measured faster (+10-15% at
    batch 256 on an H100/H200, launch-bound small updates: BENCHMARKS "scan unroll 4 vs 1"); 1 on the CPU backend,
    where it was not (`scan_unroll.py --cpu`, 2-core CPU, batch 256: 0.97-1.00x the updates/s of unroll 1 for both
    network sizes) and the update program took 1.8x as long to compile. Anything else is returned to be checked."""
    if setting == "auto":
        return 1 if jax.default_backend() == "cpu" else AUTO_SCAN_UNROLL
    if isinstance(setting, str):
        raise ValueError(f"scan_unroll={setting!r} is invalid: must be auto or an integer >= 1")
    return setting


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of the on-device loop; every field validated with a message naming it."""

    total_env_steps: int = 1_000_000
    num_envs: int = 128
    unroll_length: int = 1  # vector env steps per iteration
    updates_per_step: float = 1.0  # gradient updates per vector env step (may be < 1 or > 1)
    batch_size: int = 256
    buffer_capacity: int = 1_000_000
    # env steps (all envs together) of uniform random actions: every vector step that starts below it, so
    # ceil(warmup_steps / num_envs) vector steps
    warmup_steps: int = 10_000
    # env steps before the first update: the first iteration whose end reaches it is the first that updates, so
    # learning starts after ceil(learning_starts / (num_envs x unroll_length)) whole iterations
    learning_starts: int = 10_000
    normalize_obs: bool = True
    reward_scale: float = 1.0
    # lax.scan unroll of the update loop; "auto" (resolve_scan_unroll): 4 on a GPU/TPU backend, 1 on the CPU
    scan_unroll: Any = "auto"
    seed: int = 0
    # n-step returns: each stored transition sums the discounted rewards of up to n steps of one episode and
    # bootstraps γ^k later (k <= n, fewer where the episode ends first); 1 is the paper's one-step TD target
    n_step: int = 1
    # The iteration as TWO jitted, donated programs, env steps + buffer write, then sample + updates, compiled in
    # parallel threads: the start waits for the slower half instead of the whole (humanoid on the 2-core CPU: 44 s
    # for the one program, 31 s for its env half, 5 s for its update half). One more launch per iteration; the
    # same computation (tests/test_train.py checks the two agree). Off by default until measured on a GPU.
    split_iteration: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "scan_unroll", resolve_scan_unroll(self.scan_unroll))
        for name, lo in (("num_envs", 1), ("unroll_length", 1), ("batch_size", 1), ("scan_unroll", 1), ("n_step", 1)):
            _check_int(name, getattr(self, name), lo)
        if self.learning_starts is None:
            raise ValueError("learning_starts=null is invalid on device: must be an integer >= 0 (null, TQC+'s 'learn "
                             "once the buffer holds one batch', is the host loop's)")
        for name, lo in (("buffer_capacity", 1), ("warmup_steps", 0), ("learning_starts", 0)):
            _check_int(name, getattr(self, name), lo, 2**31)  # compared with / held in the int32 counters
        _check_int("total_env_steps", self.total_env_steps, 1)
        _check_int("seed", self.seed, 0, 2**32)  # jax.random.key keeps 32 bits: 2**32 would be seed 0 again
        per_iteration = self.num_envs * self.unroll_length
        # the loop runs whole iterations, so the budget rounds up; the state's env-step counter is int32
        if math.ceil(self.total_env_steps / per_iteration) * per_iteration >= 2**31:
            raise ValueError(f"total_env_steps={self.total_env_steps} is invalid: rounded up to whole iterations of "
                             f"num_envs x unroll_length = {per_iteration} it reaches 2**31, past the int32 counter")
        if self.buffer_capacity < per_iteration:
            raise ValueError(
                f"buffer_capacity={self.buffer_capacity} is invalid: must be >= num_envs x unroll_length = "
                f"{per_iteration} (the transitions one iteration writes into the ring)")
        if self.batch_size > self.buffer_capacity:
            raise ValueError(f"batch_size={self.batch_size} is invalid: must be <= buffer_capacity="
                             f"{self.buffer_capacity} (no update could ever draw a batch)")
        for name in ("updates_per_step", "reward_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name}={value!r} is invalid: must be a finite number > 0")
        for name in ("normalize_obs", "split_iteration"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid: must be True or False")
        if self.updates_per_iteration < 1:
            raise ValueError(
                f"updates_per_step={self.updates_per_step} with unroll_length={self.unroll_length} gives "
                f"{self.updates_per_step * self.unroll_length} updates per iteration: must be >= 1 "
                f"(raise unroll_length)"
            )

    @property
    def env_steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def updates_per_iteration(self) -> int:
        """updates_per_step × unroll_length, rounded half up (2.5 → 3; Python's `round` would give 2)."""
        return int(math.floor(self.updates_per_step * self.unroll_length + 0.5 + 1e-9))

    @property
    def replay_ratio(self) -> float:
        """Samples drawn per new transition: updates × batch / env steps (comparable across setups)."""
        return self.updates_per_iteration * self.batch_size / self.env_steps_per_iteration


class RunningStats(NamedTuple):
    """Running mean and variance of observations (Chan et al.'s parallel update)."""

    count: jax.Array
    mean: jax.Array
    var: jax.Array

    @classmethod
    def create(cls, size: int) -> "RunningStats":
        return cls(jnp.zeros(()), jnp.zeros((size,)), jnp.ones((size,)))

    def update(self, x: jax.Array) -> "RunningStats":
        x = x.reshape(-1, x.shape[-1])
        n = x.shape[0]
        batch_mean, batch_var = jnp.mean(x, 0), jnp.var(x, 0)
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        return RunningStats(total, mean, m2 / total)

    def normalize(self, x: jax.Array) -> jax.Array:
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + 1e-8), -10.0, 10.0)


def masked_stats_update(stats: RunningStats, x: jax.Array, mask: jax.Array) -> RunningStats:
    """`RunningStats.update` over the rows of x where mask is true (no-op when none is)."""
    w = mask.astype(jnp.float32)[:, None]
    n = jnp.sum(w)
    mean = jnp.sum(x * w, 0) / jnp.maximum(n, 1.0)
    var = jnp.sum((x - mean) ** 2 * w, 0) / jnp.maximum(n, 1.0)
    total = stats.count + n
    delta = mean - stats.mean
    new_mean = stats.mean + delta * n / jnp.maximum(total, 1.0)
    m2 = stats.var * stats.count + var * n + delta**2 * stats.count * n / jnp.maximum(total, 1.0)
    updated = RunningStats(total, new_mean, m2 / jnp.maximum(total, 1.0))
    return jax.tree.map(lambda a, b: jnp.where(n > 0, a, b), updated, stats)


class NStepWindow(NamedTuple):
    """The last n − 1 one-step transitions of every env, oldest first (each (n − 1, num_envs, ...)), and how
    many of them are real: the n-step transition that starts at the oldest is complete one step later."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array  # scaled, as stored
    terminated: jax.Array  # 1.0 at a true termination
    ended: jax.Array  # 1.0 where the episode ended (termination or time limit)
    next_obs: jax.Array  # the true next obs (the final one where the episode ended)
    filled: jax.Array  # int32 in [0, n − 1]


class TrainState(NamedTuple):
    agent: AgentState
    buffer: BufferState
    env_state: Any
    obs_stats: RunningStats
    episode_return: jax.Array  # (num_envs,) return of the running episodes
    env_steps: jax.Array  # int32, all envs together
    key: jax.Array
    nstep: NStepWindow | None = None  # with n_step > 1 only


def n_step_sums(xp: Any, gamma: Any, reward: Any, terminated: Any, ended: Any, next_obs: Any) -> tuple:
    """(reward, discount, next_obs) of the n-step transitions that start at index 0 of steps (n, rows, ...),
    in `xp` (jax.numpy on the device, NumPy in the host loop): the sum runs up to the first step that ends
    the episode, or n steps, reward = Σ_i γ^i r_i, next_obs the last counted step's, and discount = γ^(k−1)
    · (1 − terminated at it) for k steps counted, so the loss's γ · discount bootstraps γ^k, and not at all
    after a termination. `gamma`: a scalar or one per row."""
    n = reward.shape[0]
    # counted_i: step i is still in the episode of step 0 (no end before it)
    counted = xp.concatenate([xp.ones_like(ended[:1]), xp.cumprod(1.0 - ended[:-1], axis=0)])  # (n, rows)
    gamma = xp.asarray(gamma, reward.dtype)
    powers = gamma[None] ** xp.arange(n).astype(reward.dtype)[:, None]  # (n, 1) or (n, rows)
    last = xp.sum(counted, axis=0).astype(xp.int32) - 1  # (rows,) index of the last counted step
    terminated_last = xp.take_along_axis(terminated, last[None], axis=0)[0]
    next_obs_last = xp.take_along_axis(next_obs, last[None, :, None], axis=0)[0]
    discount = gamma ** last.astype(reward.dtype) * (1.0 - terminated_last)
    return xp.sum(counted * powers * reward, axis=0), discount, next_obs_last


def n_step_transition(window: NStepWindow, step: Transition, terminated: jax.Array, ended: jax.Array,
                      gamma: jax.Array) -> tuple[Transition, jax.Array, NStepWindow]:
    """(the n-step transition that starts at the window's oldest step, now that `step` (the newest one-step
    transition, its `terminated` and `ended` flags) completes it; whether it is one; the window moved on by
    one step).

    The sums are `n_step_sums`'. As in the usual n-step SAC, the entropy bonuses of the intermediate steps are
    left out: the target's α log π is the bootstrap step's only. While the window is still filling (the run's
    first n − 1 vector steps) no transition is complete: the flag is false and the buffer writes nothing for
    that step (a masked add), so each start is stored once, with its n-step target, when the window is full
    (until session 31 those steps stored their one-step transitions, and the n − 1 starts per env were
    stored twice)."""
    seq = jax.tree.map(lambda w, x: jnp.concatenate([w, x[None]]), (window.obs, window.action, window.reward,
                       window.terminated, window.ended, window.next_obs),
                       (step.obs, step.action, step.reward, terminated, ended, step.next_obs))
    obs, action, reward, term, end, next_obs = seq  # (n, num_envs, ...)
    n_reward, n_discount, n_next_obs = n_step_sums(jnp, gamma, reward, term, end, next_obs)
    full = window.filled >= reward.shape[0] - 1
    out = Transition(obs=obs[0], action=action[0], reward=n_reward, discount=n_discount, next_obs=n_next_obs)
    moved = NStepWindow(*(x[1:] for x in seq), filled=jnp.minimum(window.filled + 1, reward.shape[0] - 1))
    return out, full, moved


class Trainer(NamedTuple):
    init: Callable[[jax.Array], TrainState]
    iteration: Callable[[TrainState], tuple[TrainState, dict]]  # jitted, state donated
    evaluate: Callable[[AgentState, RunningStats, jax.Array], dict]  # jitted
    policy: Callable[[Any, RunningStats, jax.Array], jax.Array]  # deterministic obs -> action
    # jitted, state donated: the iteration without its updates (env steps, buffer write, normaliser) -> (state,
    # {nonfinite_at, episodes_finished, episode_return_sum}, as the iteration's metrics of those names). A resume
    # without its buffer refills it so (`tqc_jax.run`), and a benchmark times what stepping the envs costs;
    # compiled only when called
    collect: Callable[[TrainState], tuple[TrainState, dict]] | None = None


def make_trainer(env: Any, eval_env: Any, agent: Agent, cfg: TrainConfig, eval_episode_length: int = 1000,
                 eval_early_exit: bool = True, eval_device: jax.Device | None = None, eval_shards: int = 1) -> Trainer:
    """`env`, `eval_env`: from `envs.make(...)` (batched, auto-reset); `agent`: `make_tqc` / `make_sac`.
    `eval_early_exit=False` always steps evaluation `eval_episode_length` times, as Brax's evaluator does.
    `eval_device` (e.g. `jax.devices("cpu")[0]`): evaluation runs there, in a thread of its own beside training
    (`BackgroundEvaluator`); build `eval_env` under `jax.default_device(eval_device)` so its arrays live there.
    `eval_shards` (with `eval_device`): `eval_env` is one shard of the eval envs, and an evaluation steps that many."""
    if eval_device is None and eval_shards != 1:
        raise ValueError(f"eval_shards={eval_shards!r} needs an eval_device: evaluation in line runs in one piece")
    if getattr(env, "num_envs", cfg.num_envs) != cfg.num_envs:
        raise ValueError(f"num_envs={cfg.num_envs} does not match the environment's {env.num_envs}")
    obs_size, action_size = env.observation_size, env.action_size
    example = Transition(
        obs=jnp.zeros((obs_size,)), action=jnp.zeros((action_size,)), reward=jnp.zeros(()),
        discount=jnp.zeros(()), next_obs=jnp.zeros((obs_size,)),
    )

    def normalizer(stats: RunningStats):
        return stats.normalize if cfg.normalize_obs else (lambda x: x)

    def init(key: jax.Array) -> TrainState:
        key, agent_key, env_key = jax.random.split(key, 3)
        return TrainState(
            agent=agent.init(agent_key),
            buffer=buffer.init(cfg.buffer_capacity, example),
            env_state=env.reset(env_key),
            obs_stats=RunningStats.create(obs_size),
            episode_return=jnp.zeros((cfg.num_envs,)),
            env_steps=jnp.zeros((), jnp.int32),
            key=key,
            nstep=None if cfg.n_step == 1 else NStepWindow(
                obs=jnp.zeros((cfg.n_step - 1, cfg.num_envs, obs_size)),
                action=jnp.zeros((cfg.n_step - 1, cfg.num_envs, action_size)),
                reward=jnp.zeros((cfg.n_step - 1, cfg.num_envs)),
                terminated=jnp.zeros((cfg.n_step - 1, cfg.num_envs)),
                ended=jnp.zeros((cfg.n_step - 1, cfg.num_envs)),
                next_obs=jnp.zeros((cfg.n_step - 1, cfg.num_envs, obs_size)),
                filled=jnp.zeros((), jnp.int32)),
        )

    def env_step(carry, _):
        state: TrainState = carry
        key, policy_key, random_key = jax.random.split(state.key, 3)
        obs = state.env_state.obs
        policy_action = agent.act(state.agent.actor_params, normalizer(state.obs_stats)(obs), policy_key)
        random_action = jax.random.uniform(random_key, policy_action.shape, minval=-1.0, maxval=1.0)
        action = jnp.where(state.env_steps < cfg.warmup_steps, random_action, policy_action)
        next_env_state = env.step(state.env_state, action)
        truncation = next_env_state.info["truncation"]
        done = next_env_state.done
        transition = Transition(
            obs=obs,
            action=action,
            reward=next_env_state.reward * cfg.reward_scale,
            discount=1.0 - done * (1.0 - truncation),  # 0 only at a true termination
            next_obs=next_env_state.info["final_obs"],  # the true next obs, also where the env reset
        )
        episode_return = state.episode_return + next_env_state.reward
        # a non-finite reward or observation this step (the run stops at its next logging point, naming it); the
        # reward as stored, times reward_scale, so a scale that overflows float32 is named as the reward's fault
        nonfinite = jnp.stack([~jnp.all(jnp.isfinite(transition.reward)),
                               ~(jnp.all(jnp.isfinite(next_env_state.obs))
                                 & jnp.all(jnp.isfinite(next_env_state.info["final_obs"])))])
        finished = (jnp.sum(done), jnp.sum(episode_return * done), nonfinite)
        complete = jnp.ones((), bool)  # the transition is stored (n-step: only once its window is full)
        new_state = state._replace(
            env_state=next_env_state,
            episode_return=episode_return * (1.0 - done),
            env_steps=state.env_steps + cfg.num_envs,
            key=key,
        )
        if cfg.n_step > 1:
            transition, complete, window = n_step_transition(state.nstep, transition, done * (1.0 - truncation),
                                                             done, state.agent.hparams.gamma)
            new_state = new_state._replace(nstep=window)
        return new_state, (transition, complete, finished)

    def learn(state: TrainState) -> tuple[AgentState, dict]:
        key, sample_key = jax.random.split(state.key)
        batches = buffer.sample(state.buffer, sample_key, (cfg.updates_per_iteration, cfg.batch_size))
        normalize = normalizer(state.obs_stats)
        batches = batches._replace(obs=normalize(batches.obs), next_obs=normalize(batches.next_obs))
        agent_state, metrics = agent.scan_updates(state.agent, batches, unroll=cfg.scan_unroll)
        return agent_state, mean_metrics(metrics)

    def collect_steps(state: TrainState):
        start = state.env_steps
        state, (transitions, complete, (n_done, return_sum, nonfinite)) = jax.lax.scan(env_step, state, None,
                                                                                       length=cfg.unroll_length)
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), transitions)  # (T·num_envs, ...)
        if cfg.n_step == 1:
            state = state._replace(buffer=buffer.add(state.buffer, flat), obs_stats=state.obs_stats.update(flat.obs))
        else:  # the window's filling steps (the run's first n − 1) store nothing; each obs is counted once
            mask = jnp.repeat(complete, cfg.num_envs)  # (T·num_envs,), env-minor as `flat`
            state = state._replace(buffer=buffer.add(state.buffer, flat, mask),
                                   obs_stats=masked_stats_update(state.obs_stats, flat.obs, mask))
        # (reward, observation): the env step after the first vector step where one was non-finite, or -1
        step_after = start + (jnp.arange(cfg.unroll_length, dtype=start.dtype)[:, None] + 1) * cfg.num_envs
        first = jnp.min(jnp.where(nonfinite, step_after, jnp.iinfo(start.dtype).max), axis=0)
        nonfinite_at = jnp.where(jnp.any(nonfinite, axis=0), first, -1)
        return state, n_done, return_sum, nonfinite_at

    def learn_part(state: TrainState, n_done: jax.Array, return_sum: jax.Array,
                   nonfinite_at: jax.Array) -> tuple[TrainState, dict]:
        key, learn_key = jax.random.split(state.key)
        # (the buffer can still be empty there with n_step > 1, whose first n − 1 vector steps store nothing)
        learning = (state.env_steps >= max(cfg.learning_starts, 1)) & (state.buffer.size > 0)
        # No lax.cond: the updates always run and a select keeps the old learner before learning starts.
        # XLA on a GPU runs a conditional by copying its predicate to the host and waiting for it mid-program,
        # which stops the host from queueing the next iteration's kernels while this one runs (a scan's
        # known trip count needs no such read). The price is the warm-up iterations' updates, computed and
        # discarded: before `learning_starts` the buffer holds this iteration's transitions (added above), so
        # they are finite, except in an n-step run's first n − 1 vector steps, where it can be empty and its
        # samples NaN; the select drops them whatever they are.
        new_agent, new_metrics = learn(state._replace(key=learn_key))
        agent_state = jax.tree.map(lambda new, old: jnp.where(learning, new, old), new_agent, state.agent)
        metrics = jax.tree.map(lambda m: jnp.where(learning, m, jnp.zeros_like(m)), new_metrics)
        episodes = jnp.sum(n_done)
        metrics = dict(
            metrics,
            env_steps=state.env_steps,
            learning=learning,
            episodes_finished=episodes,
            episode_return=jnp.where(episodes > 0, jnp.sum(return_sum) / jnp.maximum(episodes, 1), jnp.nan),
            episode_return_sum=jnp.sum(return_sum),  # for a caller's mean over several iterations (`tqc_jax.run`)
            buffer_size=state.buffer.size,
            nonfinite_at=nonfinite_at,  # (reward, observation); `tqc_jax.run` pops it out of the metrics rows
        )
        return state._replace(agent=agent_state, key=key), metrics

    def iteration(state: TrainState) -> tuple[TrainState, dict]:
        return learn_part(*collect_steps(state))

    def policy(actor_params: Any, stats: RunningStats, obs: jax.Array) -> jax.Array:
        return agent.act(actor_params, normalizer(stats)(obs), deterministic=True)

    # looked up on the class: a wrapper around an auto-reset env forwards attributes to it, and would lose its own step
    stepper = eval_env.without_autoreset() if hasattr(type(eval_env), "without_autoreset") else eval_env

    def evaluate(agent_state: AgentState, stats: RunningStats, key: jax.Array) -> dict:
        return evaluate_actor(agent_state.actor_params, stats, key)

    def evaluate_actor(actor_params: Any, stats: RunningStats, key: jax.Array, shard: Any = 0) -> dict:
        """Deterministic policy on `eval_env` for one episode per eval env: return and length stats.
        Where the env resets each env from its own key (`reset_each`: every `envs.make` env), eval env j of
        `shard` (an int32 scalar; with n envs, env shard * n + j of the whole evaluation) starts from
        `fold_in(key, shard * n + j)`: an evaluation split into shards draws the episodes of the one in line with
        the same key, whatever the number of shards. An env without `reset_each` is reset from `key`.
        With `eval_early_exit`, stepping stops once every eval env has ended its first episode (early
        policies that fall at once cost a few steps, not `eval_episode_length`); the stop is checked
        every `chunk` steps, so a GPU reads the predicate back once a chunk, not once a step.
        An auto-reset `eval_env` is stepped without its resets (`without_autoreset`): only first
        episodes count, and the env's `reset` left out of the loop is compile time saved."""
        if hasattr(type(stepper), "reset_each"):
            n = stepper.num_envs
            env_state = stepper.reset_each(jax.vmap(lambda i: jax.random.fold_in(key, i))(
                shard * n + jnp.arange(n, dtype=jnp.int32)))
        else:
            env_state = stepper.reset(key)
        n = env_state.obs.shape[0]

        def finite(obs: jax.Array) -> jax.Array:
            return jnp.all(jnp.isfinite(obs.reshape(n, -1)), axis=1)

        def step(carry, _):
            t, env_state, ret, length, alive, bad = carry
            alive = alive * (t < eval_episode_length)  # a last chunk's steps past the limit count for nothing
            action = policy(actor_params, stats, env_state.obs)
            env_state = stepper.step(env_state, action)
            bad = bad | ((alive > 0) & ~(finite(env_state.obs) & jnp.isfinite(env_state.reward)))
            ret = ret + jnp.where(alive > 0, env_state.reward, 0.0)  # later episodes of the env count for nothing
            length = length + alive
            alive = alive * (1.0 - env_state.done)
            return (t + 1, env_state, ret, length, alive, bad), None

        init_carry = (jnp.zeros((), jnp.int32), env_state, jnp.zeros(n), jnp.zeros(n), jnp.ones(n),
                      ~finite(env_state.obs))
        if eval_early_exit:
            chunk = min(50, eval_episode_length)

            def running(carry):
                t, _, _, _, alive, _ = carry
                return (t < eval_episode_length) & jnp.any(alive > 0)

            def steps(carry):
                return jax.lax.scan(step, carry, None, length=chunk)[0]

            _, _, ret, length, _, bad = jax.lax.while_loop(running, steps, init_carry)
        else:
            (_, _, ret, length, _, bad), _ = jax.lax.scan(step, init_carry, None, length=eval_episode_length)
        return dict(
            # eval envs whose reset or first episode gave a non-finite observation or reward; `tqc_jax.run` and
            # `tqc_jax.evaluate` stop on it by name (`check_evaluation`) and pop it from the statistics
            eval_nonfinite_envs=jnp.sum(bad),
            eval_return_mean=jnp.mean(ret), eval_return_std=jnp.std(ret), eval_return_min=jnp.min(ret),
            eval_return_max=jnp.max(ret), eval_length_mean=jnp.mean(length), eval_length_std=jnp.std(length),
            eval_length_min=jnp.min(length), eval_length_max=jnp.max(length),
        )

    def collect_only(state: TrainState) -> tuple[TrainState, dict]:
        state, n_done, return_sum, nonfinite_at = collect_steps(state)
        return state, dict(nonfinite_at=nonfinite_at, episodes_finished=n_done.sum(), episode_return_sum=return_sum.sum())

    return Trainer(
        init=jax.jit(init),
        iteration=SplitIteration(jax.jit(collect_steps, donate_argnums=0), jax.jit(learn_part, donate_argnums=0))
        if cfg.split_iteration else jax.jit(iteration, donate_argnums=0),
        evaluate=jax.jit(evaluate) if eval_device is None else BackgroundEvaluator(evaluate_actor, eval_device,
                                                                                   eval_shards),
        policy=policy,
        collect=jax.jit(collect_only, donate_argnums=0),
    )


class SplitIteration:
    """The iteration as two jitted programs run one after the other (`TrainConfig.split_iteration`): `collect`
    (env steps, buffer write, normaliser: state -> (state, episodes ended, their return sum, where a reward or
    observation went non-finite)) and `learn`
    ((those) -> (state, metrics)), each donating the state. It has jit's `lower` and `_cache_size`, so
    `compile_concurrently` and the trace counts treat it as one program; its `lower(...).compile()` compiles
    the two halves in two threads (XLA releases the GIL while it compiles)."""

    def __init__(self, collect: Callable, learn: Callable):
        self.collect, self.learn = collect, learn
        self.__name__ = "iteration"

    def __call__(self, state: Any) -> tuple[Any, dict]:
        return self.learn(*self.collect(state))

    def lower(self, state: Any) -> "_SplitLowered":
        collect = self.collect.lower(state)
        return _SplitLowered(collect, self.learn.lower(*collect.out_info))

    def _cache_size(self) -> int:
        return max(self.collect._cache_size(), self.learn._cache_size())


class _SplitLowered:
    def __init__(self, collect: Any, learn: Any):
        self.collect, self.learn = collect, learn
        self.out_info = learn.out_info

    def compile(self) -> SplitIteration:
        with ThreadPoolExecutor(1, thread_name_prefix="compile-learn") as pool:
            learn = pool.submit(self.learn.compile)
            collect = self.collect.compile()
            return SplitIteration(collect, learn.result())


class _Compiled:
    """An ahead-of-time compiled program that falls back to its `jax.jit` function for arguments of
    other types than it was compiled for (a resume from a checkpoint written by another version,
    say), so precompiling never changes what a call does.

    `compiled` may also be a `concurrent.futures.Future` of the compiled program, still compiling in a
    background thread: `ready()` says whether it has finished, and a call waits for it."""

    def __init__(self, jitted: Callable, compiled: Any):
        self.jitted, self.compiled = jitted, compiled

    def ready(self) -> bool:
        """False while the program is still compiling in the background (a call would wait for it)."""
        return not isinstance(self.compiled, Future) or self.compiled.done()

    def __call__(self, *args):
        if isinstance(self.compiled, Future):
            self.compiled = self.compiled.result()  # waits, and raises what the compile raised
        if self.compiled is not None:
            try:
                return self.compiled(*args)
            except TypeError as e:  # the argument types differ: compile for them, as jit would
                import warnings

                warnings.warn(f"{getattr(self.jitted, '__name__', 'program')}: arguments differ from the ones it was "
                              f"compiled for ahead of time, compiling again ({str(e).splitlines()[0][:200]})",
                              stacklevel=2)
                self.compiled = None
        return self.jitted(*args)

    def _cache_size(self) -> int:
        return int(self.compiled is not None) + self.jitted._cache_size()


def ready(program: Callable) -> bool:
    """Whether calling `program` would run at once: False only for a `_Compiled` (or a `BackgroundEvaluator`)
    still compiling in the background; a plain `jax.jit` function (compiled at its first call) counts as ready."""
    return program.ready() if isinstance(program, (_Compiled, BackgroundEvaluator)) else True


class BackgroundEvaluator:
    """The trainer's `evaluate` on another device (the host's CPU), in a thread of its own beside training.

    On a GPU an evaluation is `eval_episode_length` sequential env steps, each a chain of small kernels: latency,
    not work, and the training iterations queue behind it on the one device (128 eval envs every 5 s took 20% of
    a 63-s ant run, BENCHMARKS.md). Here the policy's parameters, the normaliser and the key are copied to
    `device` at the evaluation point (a few hundred kB; the caller's arrays may be donated right after) and the
    episodes run there while the accelerator trains on. Evaluations run one at a time, in the order submitted.

    `shards` > 1: `evaluate_actor` steps one shard of the eval envs (built with eval_envs / shards envs), and an
    evaluation is `shards` calls of it with the same key, shard i's envs those of `evaluate_actor(..., shard=i)`,
    run in up to `threads` threads at once (default: all); their statistics combine exactly into those of all the
    envs (equal shards: the mean of the means, the variance from the means of squares, the min of the mins), so
    the result is the in-line `evaluate`'s with the same key (up to float rounding), whatever `shards` is. XLA runs
    one CPU program on about one core, so the threads are what use the host's cores: ant's 128 eval envs (2x256
    actor) took 37-43 ms a step as one call on 2 cores, 19-21 ms as 2 shards of 64 in 2 threads, 16-29 ms as 8 of 16
    in 2 threads (47-74 ms as those 8 one after the other; benchmarks/results/2026-12-18_cpu_session23_eval_shards).
    With one shard `evaluate_actor` is called with three arguments, (actor_params, stats, key).

    `submit(agent_state, stats, key)` returns a Future of the metrics (floats, plus `eval_s`: the seconds the
    evaluation itself took there); calling the object evaluates and waits. Its program is compiled for `device`
    at its first use, or ahead of time: `lower` takes the same abstract arguments as the jitted `evaluate`, and
    `compile_concurrently` hands the compile back through `set_compiled`.
    """

    def __init__(self, evaluate_actor: Callable, device: jax.Device, shards: int = 1, threads: int | None = None):
        _check_int("eval_shards", shards, 1)
        self.device, self.shards = device, shards
        self.threads = min(shards, threads or shards)
        self.jitted = jax.jit(evaluate_actor)
        self.program = _Compiled(self.jitted, None)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="evaluate")
        self._shard_pool = ThreadPoolExecutor(self.threads, thread_name_prefix="evaluate-shard") \
            if self.threads > 1 else None

    def _on_device(self, tree: Any) -> Any:
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=jax.sharding.SingleDeviceSharding(
            self.device)), tree)

    def lower(self, agent_state: AgentState, stats: RunningStats, key: jax.Array) -> Any:
        args = (agent_state.actor_params, stats, key) + ((jnp.zeros((), jnp.int32),) if self.shards > 1 else ())
        return self.jitted.lower(*self._on_device(args))

    def set_compiled(self, compiled: Any) -> None:
        """`compiled`: the program `lower(...).compile()` gives, or a Future of it."""
        self.program = _Compiled(self.jitted, compiled)

    def ready(self) -> bool:
        return self.program.ready()

    def submit(self, agent_state: AgentState, stats: RunningStats, key: jax.Array) -> Future:
        # copied (never aliased, even where `device` is the training device) and complete before the caller's
        # next donated iteration may reuse these buffers
        args = jax.block_until_ready(jax.device_put((agent_state.actor_params, stats, key), self.device,
                                                    may_alias=False))
        return self._pool.submit(self._run, args)

    def _shard(self, actor_params: Any, stats: RunningStats, key: jax.Array, shard: int | None = None
               ) -> dict[str, float]:
        """One call of the program: the whole evaluation (`shard` None, one shard) or shard `shard`'s envs."""
        extra = () if shard is None else (jax.device_put(np.int32(shard), self.device),)
        return {k: float(v) for k, v in jax.device_get(self.program(actor_params, stats, key, *extra)).items()}

    def _run(self, args: tuple) -> dict[str, float]:
        t = time.perf_counter()
        actor_params, stats, key = args
        if self.shards == 1:
            out = self._shard(actor_params, stats, key)
        else:
            shards = range(self.shards)
            if self._shard_pool is None:
                parts = [self._shard(actor_params, stats, key, i) for i in shards]
            else:
                parts = list(self._shard_pool.map(lambda i: self._shard(actor_params, stats, key, i), shards))
            out = combine_eval_stats(parts)
        return dict(out, eval_s=time.perf_counter() - t)

    def __call__(self, agent_state: AgentState, stats: RunningStats, key: jax.Array) -> dict[str, float]:
        return self.submit(agent_state, stats, key).result()


def auto_eval_shards(eval_envs: int, cpus: int) -> int:
    """`eval_shards=auto`: the most shards, at most half the host's cores, that split `eval_envs` evenly into
    shards of at least 8 envs (one on a 2-core machine; 8 shards of 16 for 128 eval envs on 16 cores)."""
    return max(d for d in range(1, max(1, cpus // 2) + 1) if eval_envs % d == 0 and (d == 1 or eval_envs // d >= 8))


def combine_eval_stats(parts: list[dict[str, float]]) -> dict[str, float]:
    """The evaluation statistics of equal-sized groups of envs as those of all of them: mean, population std,
    min and max of `eval_return` and `eval_length`; `eval_nonfinite_envs` summed."""
    out = {}
    if any("eval_nonfinite_envs" in p for p in parts):
        out["eval_nonfinite_envs"] = float(sum(p.get("eval_nonfinite_envs", 0.0) for p in parts))
    for name in ("eval_return", "eval_length"):
        means = [p[f"{name}_mean"] for p in parts]
        mean = sum(means) / len(parts)
        square = sum(p[f"{name}_std"] ** 2 + m * m for p, m in zip(parts, means)) / len(parts)
        out.update({f"{name}_mean": mean, f"{name}_std": math.sqrt(max(square - mean * mean, 0.0)),
                    # NumPy's: a NaN in any shard is the pooled value's, as jnp.min over all envs in line gives
                    f"{name}_min": float(np.min([p[f"{name}_min"] for p in parts])),
                    f"{name}_max": float(np.max([p[f"{name}_max"] for p in parts]))})
    return out


def compile_concurrently(trainer: Trainer, key: jax.Array, wait_for_evaluate: bool = True,
                         timings: dict | None = None) -> Trainer:
    """`trainer` with `init`, `iteration` and `evaluate` compiled ahead of time, the three at once.

    XLA releases the GIL while it compiles, so the three programs compile in parallel threads: the
    run starts after the slowest of them instead of after their sum, and the first evaluation does
    not stop training to compile. The state's shapes come from init's lowering, nothing runs.
    Tracing and lowering are Python and hold the GIL, so they run here one program at a time (init's,
    short, then the iteration's, the slowest compile, on the start's critical path), each program's
    compile starting as soon as it is lowered rather than after all three are.

    With `wait_for_evaluate=False` this returns once `init` and `iteration` are compiled. `evaluate` is
    lowered here too, while those two compile, but its compile starts in a background thread only after
    the iteration's has ended, so it does not slow the compiles training waits for (humanoid's training
    started at 30–36 s on an H100, 44.7 s with each program lowered and compiled in its own thread at once;
    35–38 s against 52–58 s on a 2-core CPU). Its lowering is not deferred with it: tracing holds the
    GIL and stalls training, while XLA's compile beside training does not (H100, humanoid: iterations
    took 0.6 s each during the 3.3 s of evaluate's tracing, and 15.4 ms during its compile against
    15.2 ms alone; BENCHMARKS.md).
    `ready(trainer.evaluate)` says when it can run without waiting; a caller that evaluates on a schedule
    postpones the evaluations due before then.
    `timings`, if given, receives `<name>_lowered_s` and `<name>_compiled_s` for each program: seconds
    from this call's start (evaluate's compiled time once it is done, when it compiles in the background).
    """
    t0 = time.perf_counter()
    timings = {} if timings is None else timings

    def compile_(name: str, lowered: Any) -> Any:
        out = lowered.compile()
        timings[f"{name}_compiled_s"] = time.perf_counter() - t0
        return out

    eval_key = jax.eval_shape(lambda k: jax.random.fold_in(k, 0), key)
    pool = ThreadPoolExecutor(3, thread_name_prefix="compile")
    try:
        futures = {}

        def lower(name: str, *args: Any) -> Any:
            lowered = getattr(trainer, name).lower(*args)
            timings[f"{name}_lowered_s"] = time.perf_counter() - t0
            return lowered

        # lowered in turn (Python, the GIL), compiled at once (XLA, no GIL); init first, as its lowering is
        # short and gives the state's shapes (no separate eval_shape trace), then the iteration
        lowered_init = lower("init", key)
        futures["init"] = pool.submit(compile_, "init", lowered_init)
        state = lowered_init.out_info
        futures["iteration"] = pool.submit(compile_, "iteration", lower("iteration", state))
        lowered_eval = lower("evaluate", state.agent, state.obs_stats, eval_key)  # while those two compile
        # a BackgroundEvaluator compiles for its own device and stays itself: it is handed the compile
        background = trainer.evaluate if isinstance(trainer.evaluate, BackgroundEvaluator) else None
        if wait_for_evaluate:
            futures["evaluate"] = pool.submit(compile_, "evaluate", lowered_eval)
        else:
            def after_iteration() -> Any:  # evaluate's compile comes once the iteration's has ended, beside training
                futures["iteration"].exception()  # waits; the iteration's own error is raised to the caller
                return compile_("evaluate", lowered_eval)

            futures["evaluate"] = pool.submit(after_iteration)
        if background is not None:
            background.set_compiled(futures.pop("evaluate") if not wait_for_evaluate
                                    else futures.pop("evaluate").result())
        compiled = {name: _Compiled(getattr(trainer, name),
                                    f if name == "evaluate" and not wait_for_evaluate else f.result())
                    for name, f in futures.items()}
    finally:
        pool.shutdown(wait=wait_for_evaluate)  # without waiting, the evaluate thread finishes on its own
    return trainer._replace(**compiled)
