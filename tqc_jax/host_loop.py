"""The host loop for simulators that run on the CPU (gymnasium): the same core, buffer and run directory.

Per vector step: the jitted policy acts on the batched observations (uniform random actions for the
first `warmup_steps`), the vector env steps on the host, and the step's transitions go to the SAME
device ring buffer as ONE (num_envs, row) array in one transfer (`buffer.add_rows`, the reset steps
of gymnasium's next-step auto-reset masked out). Updates run as the on-device trainer's do: one
jitted call samples (k, batch) rows and `lax.scan`s `update_fn` over them, k fixed, so UTD does not
grow the program. Their number follows `utd` (updates per stored transition) exactly on average.

TQC+ (the BipedalWalker source), each piece usable alone:
  - `utd` > 1;
  - a batch size grown from `batch_size_start` to `batch_size` over `batch_growth_updates`
    updates in `batch_size_steps` geometric sizes (32, 64, 128, 256): one compiled update program
    per size and mode (the step-by-step program, and the scan chunk where `host_scan_steps` > 0), so at
    most `batch_size_steps` compilations per mode (`HostTrainer.compiled_batch_sizes`);
  - uniform random actions for the first `warmup_steps`;
  and, which the growing batch is for, learning from the moment the buffer holds one (current) batch
  (`learning_starts=None`). The source's fourth piece, a Bayesian hyper-parameter search, is not here.

Seeds as lanes (`num_seeds` = S > 1): S independent runs, seeds `seed`, ..., `seed + S - 1`, in ONE
process: every array of the state gets a leading lane axis, the jitted step is `vmap`ped over it,
and the vector env holds S × `num_envs` envs (lane s owns envs s·num_envs ... (s+1)·num_envs − 1).
A host loop on a GPU is bound by the per-call cost on the host and by kernel latency more than by the
GPU's arithmetic, so S lanes are meant to cost much less wall-clock than S runs (not measured on a GPU
yet; on a 2-core CPU, where the arithmetic is the bottleneck, they are slower: README, BENCHMARKS.md).
`total_env_steps`, `warmup_steps` and `learning_starts` count each lane's env steps.
Lane s is the run of seed `seed + s` (its keys, its env seeds, its evaluation seeds), except that
the lanes share one update schedule: they learn in the same vector steps, the update credit
following the lanes' mean stored transitions (a lane's own count differs only by its reset steps),
and the batch-size schedule and warm-up follow the slowest lane's env steps.
`lane_hparams` gives lanes their own traced settings (gamma, tau, learning rates, target entropy,
atoms dropped): a hyper-parameter search over those in the same one process.

Scan mode (`host_scan_steps` = K > 0): at one or a few envs the host's cost of one jitted call per vector
step sets the pace, not the device. Scan mode runs K vector steps in ONE call: a `lax.scan` whose body asks
the host for the env step through an ordered `io_callback` (the host part: env step, rows, counters, update
credit, episodes; it returns the rows and flags active / learn / random) and then does on the device what a
step does (store, update where due, act on the updated actor). The keys split as step by step, so both
modes run the same steps. The program's length is fixed, so a chunk cut short would still compute its
further (no-op) steps' updates and drop them: where a whole chunk does not fit before the next metrics row,
evaluation, checkpoint, end of the run or batch-size change, those steps go step by step instead. Only a stop
rule or an interrupt still ends a chunk early.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback

from tqc_jax import buffer
from tqc_jax.agent import Agent, AgentState, Transition, mean_metrics
from tqc_jax.buffer import BufferState
from tqc_jax.config import _check_int
from tqc_jax.train import RunningStats, masked_stats_update, n_step_sums, resolve_scan_unroll


@dataclasses.dataclass(frozen=True)
class HostConfig:
    """Settings of the host loop; every field validated with a message naming it."""

    total_env_steps: int = 100_000
    num_envs: int = 1
    utd: float = 1.0  # gradient updates per stored transition
    train_freq: int = 1  # vector steps between update calls (SB3's train_freq); each call does them all at once
    batch_size: int = 256  # the final batch size
    batch_size_start: int | None = None  # TQC+: grow from this size (None: constant batch_size)
    batch_growth_updates: int = 0  # over this many updates
    batch_size_steps: int = 4  # in this many geometric sizes
    buffer_capacity: int = 1_000_000
    warmup_steps: int = 10_000  # env steps (all envs together) of uniform random actions
    learning_starts: int | None = None  # env steps before the first update; None: once one batch is stored
    normalize_obs: bool = False
    reward_scale: float = 1.0
    scan_unroll: Any = "auto"  # the update scan's unroll; auto (resolve_scan_unroll): 4 on GPU/TPU, 1 on the CPU
    seed: int = 0
    max_episodes: int | None = None  # stop after this many training episodes (e.g. "within 1000 episodes")
    solved_return: float | None = None  # stop once the mean of the last 10 training episodes reaches this
    num_seeds: int = 1  # lanes: seeds seed .. seed + num_seeds - 1 trained at once in one process (vmapped)
    n_step: int = 1  # n-step returns (NStepPacker); 1: the paper's one-step target
    # the loop's Python thread on a core of its own during the run, JAX's threads on the others (pin_main_thread):
    # "auto" pins on GPU/TPU backends with >= 2 usable cores (+30% updates/s at one env on an H100, session 12)
    pin_thread: Any = "auto"
    # scan mode: K > 0 runs K vector steps per jitted call, each env step asked of the host from inside the
    # program (io_callback), instead of one call per vector step; the same steps, keys and results. "auto"
    # (resolve_scan_steps): 100 on a GPU/TPU backend with one env and one lane and train_freq 1, else 0 (session
    # 13, H200: 634 against 430 updates/s at one env, but 590 against 785 at 16 envs)
    host_scan_steps: Any = "auto"
    # lanes with their own traced settings (HParams fields: gamma, tau, actor_lr, critic_lr, alpha_lr,
    # target_entropy, n_dropped_per_critic): name -> one value per lane, e.g. {"gamma": [0.99, 0.98]}
    lane_hparams: Any = None

    def __post_init__(self) -> None:
        if self.max_episodes is not None and (isinstance(self.max_episodes, bool) or not isinstance(self.max_episodes, int)
                                              or self.max_episodes < 1):
            raise ValueError(f"max_episodes={self.max_episodes!r} is invalid: must be null or an integer >= 1")
        if self.solved_return is not None and (isinstance(self.solved_return, bool)
                                               or not isinstance(self.solved_return, (int, float))
                                               or not math.isfinite(self.solved_return)):
            raise ValueError(f"solved_return={self.solved_return!r} is invalid: must be null or a finite number")
        object.__setattr__(self, "scan_unroll", resolve_scan_unroll(self.scan_unroll))
        if self.host_scan_steps == "auto":
            object.__setattr__(self, "host_scan_steps",
                               resolve_scan_steps(self.num_envs, self.num_seeds, self.train_freq))
        elif isinstance(self.host_scan_steps, str):
            raise ValueError(f"host_scan_steps={self.host_scan_steps!r} is invalid: must be auto or an integer >= 0")
        _check_int("buffer_capacity", self.buffer_capacity, 1, 2**31)  # the ring's int32 write pointer and size
        for name, lo in (("total_env_steps", 1), ("num_envs", 1), ("batch_size", 1),
                         ("warmup_steps", 0), ("batch_growth_updates", 0), ("batch_size_steps", 1),
                         ("train_freq", 1), ("scan_unroll", 1), ("num_seeds", 1), ("n_step", 1),
                         ("host_scan_steps", 0)):
            _check_int(name, getattr(self, name), lo)
        _check_int("seed", self.seed, 0, 2**32 - self.num_seeds + 1)  # 32-bit keys; lanes use seed .. seed+lanes-1
        if self.batch_size > self.buffer_capacity:
            raise ValueError(f"batch_size={self.batch_size} is invalid: must be <= buffer_capacity="
                             f"{self.buffer_capacity} (no update could ever draw a batch)")
        if self.batch_growth_updates > 0 and self.batch_size_start is None:
            raise ValueError(f"batch_growth_updates={self.batch_growth_updates} needs batch_size_start (the size the "
                             f"batch grows from to batch_size={self.batch_size}); set it, or leave "
                             "batch_growth_updates 0 for a constant batch")
        for name in ("batch_size_start", "learning_starts"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < (1 if name == "batch_size_start" else 0)):
                raise ValueError(f"{name}={value!r} is invalid: must be null or an integer >= "
                                 f"{1 if name == 'batch_size_start' else 0}")
        if self.batch_size_start is not None and self.batch_size_start > self.batch_size:
            raise ValueError(f"batch_size_start={self.batch_size_start} is invalid: must be <= batch_size={self.batch_size}")
        if (self.batch_size_start is not None and self.batch_size_start < self.batch_size
                and self.batch_size_steps < 2):
            raise ValueError(f"batch_size_start={self.batch_size_start} needs batch_size_steps >= 2 (the sizes the batch "
                             f"grows through to batch_size={self.batch_size}); got {self.batch_size_steps}")
        if self.batch_size_start is not None and self.batch_size_start < self.batch_size and self.batch_growth_updates == 0:
            # the schedule would be printed and never run: every update would draw batch_size
            raise ValueError(f"batch_size_start={self.batch_size_start} needs batch_growth_updates > 0 (the updates "
                             f"over which the batch grows to batch_size={self.batch_size}); set it, or set "
                             "batch_size_start=null for a constant batch")
        for name in ("utd", "reward_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name}={value!r} is invalid: must be a finite number > 0")
        if not (isinstance(self.pin_thread, bool) or self.pin_thread == "auto"):
            raise ValueError(f"pin_thread={self.pin_thread!r} is invalid: must be auto, true or false")
        if not isinstance(self.normalize_obs, bool):
            raise ValueError(f"normalize_obs={self.normalize_obs!r} is invalid: must be True or False")
        if self.lane_hparams is not None:
            from tqc_jax.agent import HParams
            from tqc_jax.config import check_hparam

            if not hasattr(self.lane_hparams, "keys") and not isinstance(self.lane_hparams, tuple):
                raise ValueError(f"lane_hparams={self.lane_hparams!r} is invalid: must be a mapping of setting -> "
                                 "one value per lane, e.g. {gamma: [0.99, 0.98]}")
            items = dict(self.lane_hparams)
            if self.num_seeds < 2 or not items:
                raise ValueError(f"lane_hparams={items!r} is invalid: it needs num_seeds >= 2 lanes and at least "
                                 f"one setting (num_seeds={self.num_seeds})")
            for name, values in items.items():
                if name not in HParams._fields:
                    raise ValueError(f"lane_hparams has unknown key {name!r}: allowed are {list(HParams._fields)}")
                if isinstance(values, (np.ndarray, jax.Array)) and np.ndim(values) == 0:
                    values = values.item()  # one number, not a list: refused below
                values = list(values) if hasattr(values, "__iter__") and not isinstance(values, str) else values
                if isinstance(values, list):  # NumPy / JAX scalars as the Python numbers they hold (as algo.* takes them)
                    values = [v.item() if isinstance(v, (np.generic, np.ndarray, jax.Array)) and np.ndim(v) == 0
                              else v for v in values]
                if (not isinstance(values, list) or len(values) != self.num_seeds
                        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                   for v in values)):
                    raise ValueError(f"lane_hparams.{name}={values!r} is invalid: must be a list of num_seeds="
                                     f"{self.num_seeds} finite numbers, one per lane")
                for v in values:  # the ranges the algorithm's config enforces (atoms dropped: >= 0 here, < M at init)
                    if name == "n_dropped_per_critic":
                        if v < 0 or v != int(v):
                            raise ValueError(f"lane_hparams.{name}={v!r} is invalid: must be an integer >= 0 "
                                             "(atoms dropped per critic)")
                    else:
                        check_hparam(f"lane_hparams.{name}", name, v)
                items[name] = values
            object.__setattr__(self, "lane_hparams",
                               tuple((k, tuple(float(v) for v in items[k])) for k in sorted(items)))
        if self.host_scan_steps > 0 and self.train_freq > 1:
            raise ValueError(f"host_scan_steps={self.host_scan_steps} needs train_freq=1 (got {self.train_freq}): the "
                             "scan computes every step's updates and keeps those due, so it would compute "
                             f"{self.train_freq}x the updates; use one or the other")
        if self.buffer_capacity < self.num_envs:
            raise ValueError(f"buffer_capacity={self.buffer_capacity} is invalid: must be >= num_envs={self.num_envs}")

    @property
    def updates_per_call(self) -> int:
        """Updates in one compiled call: ceil(utd × num_envs × train_freq), so at most one call per vector
        step (per `train_freq` vector steps); calls follow the update credit (utd × stored transitions), so
        the updates are exact on average whatever the call size. `train_freq` > 1 is SB3's `train_freq` with
        `gradient_steps` = utd × num_envs × train_freq (RL Zoo's BipedalWalker TQC: 64 and 64): fewer, longer
        calls, each update drawn from the buffer as it stood when its call began."""
        return max(1, math.ceil(self.utd * self.num_envs * self.train_freq - 1e-9))

    @property
    def batch_sizes(self) -> tuple[int, ...]:
        """The distinct batch sizes of the schedule, smallest first."""
        if self.batch_size_start is None or self.batch_size_start == self.batch_size or self.batch_size_steps == 1:
            return (self.batch_size,)
        n = self.batch_size_steps
        ratio = (self.batch_size / self.batch_size_start) ** (1.0 / (n - 1))
        sizes = [int(round(self.batch_size_start * ratio**i)) for i in range(n)]
        sizes[-1] = self.batch_size
        return tuple(sorted(set(sizes)))

    def batch_size_at(self, updates: int) -> int:
        """Batch size for the call starting at `updates` done: the sizes in equal shares of the growth."""
        sizes = self.batch_sizes
        if len(sizes) == 1 or self.batch_growth_updates == 0:
            return sizes[-1]
        share = min(updates / self.batch_growth_updates, 1.0)
        return sizes[min(int(share * len(sizes)), len(sizes) - 1)]


class HostState(NamedTuple):
    """With lanes (num_seeds > 1) every array has a leading lane axis, the counters env_steps and
    episodes too (one per lane); updates and update_credit are the lanes' shared schedule."""

    agent: AgentState
    buffer: BufferState
    obs_stats: RunningStats
    key: jax.Array
    env_steps: jax.Array  # int32 counters, host-side numbers kept as arrays for checkpoints
    updates: jax.Array
    episodes: jax.Array
    update_credit: jax.Array  # float: updates owed (utd × stored transitions − updates done)


def initial_key(cfg: HostConfig) -> jax.Array:
    """The key `HostTrainer.init` takes: key(seed), or with lanes the stacked keys key(seed + s)."""
    if cfg.num_seeds == 1:
        return jax.random.key(cfg.seed)
    return jnp.stack([jax.random.key(cfg.seed + s) for s in range(cfg.num_seeds)])


def check_lane_hparams(cfg: HostConfig, algo_cfg: Any) -> None:
    """`lane_hparams` against the algorithm's config, before anything is built or written: a setting the
    algorithm has no traced value for (n_dropped_per_critic under SAC), atoms dropped outside [0, n_quantiles).
    (`HostTrainer.init` checks the same against the agent itself, for a trainer built without a run.)"""
    from tqc_jax.agent import HParams

    for name, values in cfg.lane_hparams or ():
        if not hasattr(algo_cfg, name):
            takes = [k for k in HParams._fields if hasattr(algo_cfg, k)]
            raise ValueError(f"lane_hparams.{name} does not apply to this algorithm ({type(algo_cfg).__name__} has "
                             f"no {name}); the settings it takes per lane are {takes}")
        if name == "n_dropped_per_critic" and max(values) >= algo_cfg.n_quantiles:
            raise ValueError(f"lane_hparams.n_dropped_per_critic={[int(v) for v in values]} is invalid: each must be "
                             f"in [0, {algo_cfg.n_quantiles}) (algo.n_quantiles={algo_cfg.n_quantiles})")


def check_lane(index: int, cfg: HostConfig) -> None:
    """A valid lane index of `cfg`'s run, else an error naming the run's lanes."""
    if cfg.num_seeds == 1:
        if index != 0:
            raise ValueError(f"lane={index!r} is invalid: this run has one seed (lane 0)")
    elif isinstance(index, bool) or not isinstance(index, numbers.Integral) or not 0 <= index < cfg.num_seeds:
        raise ValueError(f"lane={index!r} is invalid: this run's lanes are 0..{cfg.num_seeds - 1} "
                         f"(seeds {cfg.seed}..{cfg.seed + cfg.num_seeds - 1})")


def lane(tree: Any, index: int, cfg: HostConfig) -> Any:
    """Lane `index` of a lane-stacked pytree (the tree itself without lanes). 0-d leaves are the
    lanes' shared values (HostState's updates, update_credit) and stay as they are."""
    check_lane(index, cfg)
    if cfg.num_seeds == 1:
        return tree
    return jax.tree.map(lambda x: x[index] if np.ndim(x) else x, tree)


class HostTrainer(NamedTuple):
    init: Callable[[jax.Array], HostState]
    policy: Callable[[Any, RunningStats, jax.Array], jax.Array]  # deterministic obs -> action
    first_action: Callable  # jitted (actor_params, stats, obs, key, random) -> action in [-1, 1]
    # (carry (agent, buffer, stats, key), packed, random, learn, batch_size) -> (carry, action, metrics): the
    # metrics a mapping name -> value (a learning step's as StackedMetrics, {} for a step that only stores)
    step: Callable
    # compiled: one program per batch size that learns, one that only stores and acts (before learning)
    compiled_batch_sizes: Callable[[], list[int]]
    compiled_programs: Callable[[], dict[int, int]]  # batch size -> programs compiled for it (1 each)
    cfg: HostConfig
    row_size: int
    packed_width: int  # one vector step's host→device array: the rows, the keep mask, (n-step) the current obs
    store_programs: Callable[[], int] = lambda: 0  # programs compiled for the step without updates (1)
    evaluate: Callable | None = None  # (agent_state, stats, key) -> dict, set where the eval env is built
    eval_env: Any = None
    # scan mode (host_scan_steps = K > 0): (carry, action, batch_size, callback) -> (carry, action, i ->
    # StackedMetrics of step i, learned (K,)): K vector steps in ONE call, each env step asked of `callback`
    scan: Callable | None = None
    scan_programs: Callable[[], dict[int, int]] = lambda: {}  # batch size -> scan programs compiled (1 each)


class StackedMetrics(Mapping):
    """A learning step's metrics as ONE device array (..., total size), each metric flattened into its slice
    of the last axis: one result of the call instead of one per metric. Each result costs the call on the
    host (a buffer and an array object each; 24 µs of a 209 µs toy call for 9 metrics on the 2-core CPU,
    BENCHMARKS.md), and the host reads the metrics only at logging points. Read as a mapping name -> NumPy
    value of the metric's own shape (with lanes, a leading lane axis); the first read copies the whole
    array to the host once."""

    def __init__(self, layout: tuple[tuple[str, tuple[int, ...]], ...], values: jax.Array):
        self.values, self._host = values, None
        self._slices, start = {}, 0
        for name, shape in layout:
            size = math.prod(shape)
            self._slices[name] = (start, start + size, shape)
            start += size

    def __getitem__(self, name: str) -> np.ndarray:
        if self._host is None:
            self._host = np.asarray(self.values)
        start, stop, shape = self._slices[name]  # KeyError for an unknown name, as a dict
        return self._host[..., start:stop].reshape(self._host.shape[:-1] + shape)

    def __iter__(self):
        return iter(self._slices)

    def __len__(self) -> int:
        return len(self._slices)


def stack_metrics(metrics: dict) -> tuple[tuple[tuple[str, tuple[int, ...]], ...], jax.Array]:
    """(layout, values) of `StackedMetrics`: the metrics in sorted name order, each flattened, as float32."""
    layout = tuple((name, tuple(jnp.shape(metrics[name]))) for name in sorted(metrics))
    values = jnp.concatenate([jnp.ravel(jnp.asarray(metrics[name], jnp.float32)) for name, _ in layout])
    return layout, values


def make_host_trainer(obs_size: int, action_size: int, agent: Agent, cfg: HostConfig) -> HostTrainer:
    """The jitted pieces of the host loop. `step` is ONE compiled call per vector step (per batch
    size): store the step's rows, maybe run `updates_per_call` updates, and act on the new obs."""
    example = Transition(obs=jnp.zeros((obs_size,)), action=jnp.zeros((action_size,)), reward=jnp.zeros(()),
                         discount=jnp.zeros(()), next_obs=jnp.zeros((obs_size,)))
    row_size = 2 * obs_size + action_size + 2
    # the packed step: the rows, the keep-mask column and, with n_step > 1, the envs' current obs (a row's next_obs
    # is then the bootstrap obs of the start n − 1 steps back, not what the policy acts on next)
    packed_width = row_size + 1 + (obs_size if cfg.n_step > 1 else 0)

    def normalizer(stats: RunningStats):
        return stats.normalize if cfg.normalize_obs else (lambda x: x)

    lanes = cfg.num_seeds

    def init_one(key: jax.Array) -> HostState:
        key, agent_key = jax.random.split(key)
        return HostState(
            agent=agent.init(agent_key), buffer=buffer.init(cfg.buffer_capacity, example),
            obs_stats=RunningStats.create(obs_size), key=key,
            env_steps=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32),
            episodes=jnp.zeros((), jnp.int32), update_credit=jnp.zeros((), jnp.float32),
        )

    def init(key: jax.Array) -> HostState:
        """From `initial_key(cfg)`: one key, or with lanes one per lane."""
        if lanes == 1:
            return init_one(key)
        if key.shape != (lanes,):
            raise ValueError(f"init: with num_seeds={lanes} the key must hold one key per lane, shape ({lanes},); "
                             f"got {key.shape} (use host_loop.initial_key(cfg))")
        state = jax.jit(jax.vmap(init_one))(key)
        if cfg.lane_hparams:  # each lane's own settings, traced leaves of its state
            hp = state.agent.hparams
            missing = [k for k, _ in cfg.lane_hparams if getattr(hp, k) is None]
            if missing:
                raise ValueError(f"lane_hparams {missing} do not apply to this algorithm (its state has no such setting)")
            n_atoms = getattr(agent.critic, "n_outputs", None)  # TQC: the atoms per critic
            for k, values in cfg.lane_hparams:
                if k == "n_dropped_per_critic" and n_atoms is not None and max(values) >= n_atoms:
                    raise ValueError(f"lane_hparams.n_dropped_per_critic={list(values)} is invalid: each must be "
                                     f"in [0, {n_atoms}) (algo.n_quantiles={n_atoms})")
            hp = hp._replace(**{k: jnp.asarray(v, jnp.float32) for k, v in cfg.lane_hparams})
            state = state._replace(agent=state.agent._replace(hparams=hp))
        return state._replace(updates=state.updates[0], update_credit=state.update_credit[0])

    def act_one(actor_params, stats, obs, key, random):
        policy_key, random_key = jax.random.split(key)
        action = agent.act(actor_params, normalizer(stats)(obs), policy_key)
        uniform = jax.random.uniform(random_key, action.shape, minval=-1.0, maxval=1.0)
        return jnp.where(random, uniform, action)

    def act(actor_params, stats, obs, key, random):
        """obs (S·num_envs, obs_size) with lanes: each lane acts on its own envs' rows."""
        if lanes == 1:
            return act_one(actor_params, stats, obs, key, random)
        obs = obs.reshape((lanes, -1) + obs.shape[1:])
        action = jax.vmap(act_one, in_axes=(0, 0, 0, 0, None))(actor_params, stats, obs, key, random)
        return action.reshape((-1,) + action.shape[2:])

    @jax.jit
    def _policy(actor_params, stats, obs):
        return agent.act(actor_params, normalizer(stats)(obs), deterministic=True)

    k = cfg.updates_per_call
    step_fns: dict[int, Callable] = {}
    metric_layout: list = []  # StackedMetrics' layout of the update's metrics: set when a learning step is traced

    def learn(agent_state, buffer_state, stats, key, batch_size: int):
        batches = buffer.sample(buffer_state, key, (k, batch_size))
        normalize = normalizer(stats)
        batches = batches._replace(obs=normalize(batches.obs), next_obs=normalize(batches.next_obs))
        agent_state, metrics = agent.scan_updates(agent_state, batches, unroll=cfg.scan_unroll)
        return agent_state, mean_metrics(metrics)

    def store(buffer_state, stats, key, packed):
        """packed (n, packed_width): the rows and the keep-mask column, stored; the key split in here (an
        eager split on the host would be extra device ops every step) into (next key, learn key, act key)."""
        rows, mask = packed[:, :row_size], packed[:, row_size] > 0.5
        buffer_state = buffer.add_rows(buffer_state, rows, mask)
        stats = masked_stats_update(stats, rows[:, :obs_size], mask)
        new_obs = packed[:, row_size + 1:] if packed_width > row_size + 1 else rows[:, -obs_size:]
        return buffer_state, stats, new_obs, jax.random.split(key, 3)

    def per_lane(fn: Callable, n_lane_args: int) -> Callable:
        """fn(*lane_args, packed, random) over the lanes (vmapped; packed (S·n, packed_width), lane s's rows
        s·n ... (s+1)·n − 1), the action back as (S·n, action_size); fn itself without lanes."""
        if lanes == 1:
            return fn

        def over_lanes(*args):
            *lane_args, packed, random = args
            out = jax.vmap(fn, in_axes=(0,) * n_lane_args + (0, None))(
                *lane_args, packed.reshape((lanes, -1, packed.shape[-1])), random)
            return out[0], out[1].reshape((-1, out[1].shape[-1])), *out[2:]

        return over_lanes

    def learning_step(carry, packed, random, batch_size: int, learn_now=None):
        """One lane's vector step with `k` updates: store the rows, update, act on the updated actor. With
        `learn_now` (scan mode, a traced flag) the update is kept only where it holds (computed and dropped
        otherwise, as the on-device trainer does before learning starts)."""
        agent_state, buffer_state, stats, key = carry
        buffer_state, stats, new_obs, (key, learn_key, act_key) = store(buffer_state, stats, key, packed)
        updated, metrics = learn(agent_state, buffer_state, stats, learn_key, batch_size)
        if learn_now is None:
            agent_state = updated
        else:
            agent_state = jax.tree.map(lambda new, old: jnp.where(learn_now, new, old), updated, agent_state)
        action = act_one(agent_state.actor_params, stats, new_obs, act_key, random)
        layout, stacked = stack_metrics(metrics)
        metric_layout[:] = [layout]
        return (agent_state, buffer_state, stats, key), action, stacked

    def make_step(batch_size: int) -> Callable:
        """The step with `k` updates at `batch_size`. Whether a step learns is known on the host, so it
        picks the program and the step holds no `lax.cond`: where XLA does not put a conditional into a
        command buffer (CUDA graph), a GPU reads its predicate back to the host mid-step and launches the
        branch kernel by kernel."""

        def step_one(carry, packed, random):
            """carry (agent, buffer, stats, key): all of it donated and updated."""
            return learning_step(carry, packed, random, batch_size)

        return jax.jit(per_lane(step_one, 1), donate_argnums=0)

    def store_one(small, actor_params, packed, random):
        """The step without updates takes only what it reads: (buffer, stats, key), donated, and the actor's
        parameters, not the critics, targets and optimiser states. Each argument leaf costs a call about
        9 µs on an H100 (BENCHMARKS.md), so this step passes ~15 leaves instead of the carry's 64."""
        buffer_state, stats, new_obs, (key, _, act_key) = store(*small, packed)  # the split as when learning
        return (buffer_state, stats, key), act_one(actor_params, stats, new_obs, act_key, random)

    store_jit = jax.jit(per_lane(store_one, 2), donate_argnums=0)

    def store_and_act(carry, packed, random):
        agent_state, buffer_state, stats, key = carry
        small, action = store_jit((buffer_state, stats, key), agent_state.actor_params, packed, random)
        return (agent_state, *small), action, {}

    scan_fns: dict[int, Callable] = {}
    scan_callback: list[Callable] = [lambda action: None]  # the running loop's host part, set by `scan`
    num_rows = lanes * cfg.num_envs

    def make_scan(batch_size: int) -> Callable:
        """`host_scan_steps` vector steps in one call. Each step hands the action to the host through an
        ordered `io_callback`, which steps the envs and returns the step's packed rows and three flags:
        active (0: a no-op step that changes nothing: the chunk ended early on the host), learn (this step's
        updates are kept) and random (the next action is uniform). The keys are split as the step-by-step
        loop splits them, so both modes follow the same random stream."""
        packed_shape = jax.ShapeDtypeStruct((num_rows, packed_width), jnp.float32)
        flags_shape = jax.ShapeDtypeStruct((3,), jnp.int32)

        def host_part(action):
            return scan_callback[0](action)

        def body(c, _):
            carry, action = c
            packed, flags = io_callback(host_part, (packed_shape, flags_shape), action, ordered=True)
            active, learn_now, random = flags[0] > 0, flags[1] > 0, flags[2] > 0
            if lanes == 1:
                new_carry, new_action, stacked = learning_step(carry, packed, random, batch_size, learn_now)
            else:
                new_carry, new_action, stacked = jax.vmap(
                    lambda c_, p_: learning_step(c_, p_, random, batch_size, learn_now))(
                        carry, packed.reshape((lanes, -1, packed.shape[-1])))
                new_action = new_action.reshape((-1, new_action.shape[-1]))
            # a no-op step leaves the key and the action as they were (the rows' mask is all 0 there and the
            # update is dropped, so the buffer, the normaliser and the learner are unchanged already)
            key = jnp.where(active, new_carry[3], carry[3])
            return ((*new_carry[:3], key), jnp.where(active, new_action, action)), (stacked, learn_now & active)

        def run_scan(carry, action):
            (carry, action), (stacked, learned) = jax.lax.scan(body, (carry, action), None, length=cfg.host_scan_steps)
            return carry, action, stacked, learned

        return jax.jit(run_scan, donate_argnums=0)

    def scan(carry, action, batch_size: int, callback: Callable):
        """The chunk of `host_scan_steps` vector steps; `callback(action (rows, action_size) NumPy)` steps the
        envs and returns (packed rows, flags (active, learn, random) int32)."""
        if batch_size not in scan_fns:
            scan_fns[batch_size] = make_scan(batch_size)
        scan_callback[0] = callback
        carry, action, stacked, learned = scan_fns[batch_size](carry, action)
        return carry, action, lambda i: StackedMetrics(metric_layout[0], stacked[i]), learned

    # `random` as one of two arrays already on the device: a Python bool argument is put on the device anew
    # by every call, a host-to-device transfer of its own beside the step's one (`packed`)
    flags = (jnp.asarray(False), jnp.asarray(True))

    def step(carry, packed, random, learn_now, batch_size: int):
        if isinstance(random, (bool, np.bool_)):
            random = flags[bool(random)]
        if not learn_now:
            return store_and_act(carry, packed, random)
        if batch_size not in step_fns:
            step_fns[batch_size] = make_step(batch_size)
        carry, action, stacked = step_fns[batch_size](carry, packed, random)
        return carry, action, StackedMetrics(metric_layout[0], stacked)

    return HostTrainer(init=init, policy=lambda p, s, o: _policy(p, s, o), first_action=jax.jit(act), step=step,
                       compiled_batch_sizes=lambda: sorted(set(step_fns) | set(scan_fns)),
                       compiled_programs=lambda: {b: f._cache_size() for b, f in step_fns.items()},
                       store_programs=store_jit._cache_size, cfg=cfg, row_size=row_size, packed_width=packed_width,
                       scan=scan if cfg.host_scan_steps > 0 else None,
                       scan_programs=lambda: {b: f._cache_size() for b, f in scan_fns.items()})


# Queue the action's device→host copy right after the step is dispatched, so it starts the moment the step
# ends on the device and the bookkeeping below runs meanwhile; without it the copy is only asked for at the
# fetch (`np.asarray`). Results are the same either way; a switch for benchmarks/host_loop_throughput.py.
ASYNC_ACTION_COPY = True


# what an env call raises once the async env's worker processes have ended (a signal to the process group, e.g.
# a terminal's Ctrl-C or a scheduler's SIGTERM, reaches them too): BrokenPipeError or ConnectionResetError on a
# send, EOFError on a receive. Not every OSError: a full disk in the same step is a fault, and is raised as one
ENDED_WORKER_ERRORS = (ConnectionError, EOFError)


def thread_affinities() -> dict[int, set[int]]:
    """Each live thread of this process: its id and the cores it may run on. A thread that ends between the
    listing and its read (a compile's worker thread, say) is left out rather than raising."""
    import os

    found = {}
    for t in os.listdir("/proc/self/task"):
        try:
            found[int(t)] = os.sched_getaffinity(int(t))
        except OSError:  # ended meanwhile
            pass
    return found


def pin_main_thread() -> dict:
    """The calling (Python) thread on one core of its own, every other thread of the process (JAX's runtime,
    once its client is up) on the remaining usable cores; threads created later inherit their creator's
    set. Returns {"main": core, "others": cores}; needs 2 usable cores (ValueError otherwise)."""
    import os
    import threading

    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise ValueError(f"pinning the host loop's thread needs at least 2 usable cores; this process has {len(cores)}")
    me = threading.get_native_id()
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setaffinity(tid, {cores[0]} if tid == me else set(cores[1:]))
        except OSError:  # a thread that ended meanwhile
            pass
    return {"main": cores[0], "others": cores[1:]}


AUTO_SCAN_STEPS = 100  # the vector steps of one scan-mode call that host_scan_steps=auto picks


def resolve_scan_steps(num_envs: int, num_seeds: int, train_freq: int) -> int:
    """`host_scan_steps=auto`: scan mode (AUTO_SCAN_STEPS steps a call) where it was measured faster, a GPU/TPU
    backend at one env and one lane with train_freq 1 (the loop's per-call host cost sets the pace there);
    otherwise step by step. On the CPU backend XLA runs the scan's callbacks inside the call and scan mode is
    slower; at 16 envs (16 updates a step) it was slower too, 590 against 785 updates/s on an H200, in a run whose
    rows cut every chunk short (wasted updates, since fixed: `chunk_fits`); 16 envs are not remeasured."""
    if jax.default_backend() == "cpu" or (num_envs, num_seeds, train_freq) != (1, 1, 1):
        return 0
    return AUTO_SCAN_STEPS


def resolve_pin(setting: Any) -> bool:
    """Whether `pin_thread` pins this run: true, false, or "auto" (a GPU/TPU backend and >= 2 usable cores;
    on the CPU backend XLA's own compute threads would lose the pinned core)."""
    import os

    if setting != "auto":
        return bool(setting)
    return jax.default_backend() != "cpu" and len(os.sched_getaffinity(0)) >= 2


def fill_packed(packed: np.ndarray, obs: np.ndarray, action: np.ndarray, step: dict[str, np.ndarray],
                reward_scale: float) -> np.ndarray:
    """One vector step as the buffer's rows (obs, action, reward, discount, next_obs) plus a keep-mask
    column, written in place into `packed` (n, row_size + 1): the step's single host→device array."""
    o, a = obs.shape[1], action.shape[1]
    packed[:, :o] = obs
    packed[:, o:o + a] = action
    packed[:, o + a] = step["reward"] * reward_scale
    packed[:, o + a + 1] = 1.0 - step["terminated"].astype(np.float32)  # 0 only at a termination
    packed[:, o + a + 2:-1] = step["next_obs"]
    packed[:, -1] = step["valid"]
    return packed


class NStepPacker:
    """n-step transitions for the host loop, built on the host from each env's last n − 1 vector steps with
    the on-device trainer's sums (`train.n_step_sums`, in NumPy here; the entropy bonuses of the intermediate
    steps left out). Each vector step writes, per env, the transition that
    starts n − 1 vector steps earlier, kept where that start was a real transition (not a next-step
    auto-reset step, which never lies inside a counted sum: it only follows an ended step). The run's
    first n − 1 vector steps (the window filling) keep no row, so each start is stored once, with its n-step
    target, as on device (until session 31 they stored their one-step transitions, and those starts were
    stored twice). A resume starts a fresh window, as the host simulators restart their episodes anyway.
    `complete`: whether the last `fill` kept rows of n-step transitions (false while the window fills)."""

    def __init__(self, n: int, num_rows: int, obs_size: int, action_size: int, gamma: np.ndarray):
        self.n, self.filled, self.complete = n, 0, False
        self.gamma = np.broadcast_to(np.asarray(gamma, np.float64), (num_rows,))  # one per env row
        m = n - 1
        self.obs, self.next_obs = np.zeros((m, num_rows, obs_size)), np.zeros((m, num_rows, obs_size))
        self.action = np.zeros((m, num_rows, action_size))
        self.reward, self.terminated, self.ended, self.valid = (np.zeros((m, num_rows)) for _ in range(4))

    def fill(self, packed: np.ndarray, obs: np.ndarray, action: np.ndarray, step: dict[str, np.ndarray],
             reward_scale: float) -> np.ndarray:
        """`fill_packed` with the n-step transitions: the vector step's single host→device array, its last
        `obs_size` columns the envs' current obs (what the policy acts on next)."""
        o, a = obs.shape[1], action.shape[1]
        packed[:, -o:] = step["next_obs"]
        rows = packed[:, :-o]  # a view: the rows and the keep mask, as `fill_packed` writes them
        self.complete = self.filled >= self.n - 1
        if not self.complete:  # the window fills: no transition is complete, no row is kept
            rows[:] = 0.0
        now = (obs, action, step["reward"] * reward_scale, step["terminated"].astype(np.float64),
               (step["terminated"] | step["truncated"]).astype(np.float64), step["next_obs"],
               step["valid"].astype(np.float64))
        seq = [np.concatenate([w, np.asarray(x, np.float64)[None]]) for w, x in
               zip((self.obs, self.action, self.reward, self.terminated, self.ended, self.next_obs, self.valid), now)]
        s_obs, s_action, s_reward, s_term, s_end, s_next, s_valid = seq  # (n, num_rows, ...)
        if self.complete:
            reward, discount, next_obs = n_step_sums(np, self.gamma, s_reward, s_term, s_end, s_next)
            rows[:, :o] = s_obs[0]
            rows[:, o:o + a] = s_action[0]
            rows[:, o + a] = reward
            rows[:, o + a + 1] = discount
            rows[:, o + a + 2:-1] = next_obs
            rows[:, -1] = s_valid[0]
        self.obs, self.action, self.reward, self.terminated, self.ended, self.next_obs, self.valid = (x[1:] for x in seq)
        self.filled = min(self.filled + 1, self.n - 1)
        return packed


def evaluate(trainer: HostTrainer, eval_env, agent_state: AgentState, stats: RunningStats,
             seed: int | list[int], where: str = "") -> dict:
    """One episode per eval env with the deterministic policy: return and length statistics. A non-finite
    observation from the reset, or observation or reward in an env's first episode, stops it by name
    (NonFiniteError, `where` saying which evaluation, e.g. " at env step 1,024"; in a run, after its row, as
    any failed evaluation)."""
    from tqc_jax.run import NonFiniteError

    obs = eval_env.reset(seed=seed)
    finite = np.isfinite(obs).reshape(len(obs), -1).all(axis=1)
    if not finite.all():
        raise NonFiniteError(f"non-finite observation from the eval env's reset{where} (eval envs "
                             f"{np.flatnonzero(~finite).tolist()} of {len(obs)}); the evaluation stopped")
    n = eval_env.num_envs
    returns, lengths = np.full(n, np.nan), np.zeros(n)
    done = np.zeros(n, bool)
    t = 0
    while not done.all():
        action = np.asarray(trainer.policy(agent_state.actor_params, stats, jnp.asarray(obs)))
        step = eval_env.step(action)
        t += 1
        bad = ~done & step["valid"] & ~(np.isfinite(step["next_obs"]).reshape(n, -1).all(axis=1)
                                        & np.isfinite(step["reward"]))
        if bad.any():
            raise NonFiniteError(f"non-finite observation or reward from the eval env at its episode step {t}{where} "
                                 f"(eval envs {np.flatnonzero(bad).tolist()} of {n}); the evaluation stopped")
        ended = step["terminated"] | step["truncated"]
        first = ended & ~done  # each env's first episode only; episode_returns are in env order of `ended`
        returns[first] = step["episode_returns"][first[ended]]
        lengths[first] = step["episode_lengths"][first[ended]]
        done |= ended
        obs = step["next_obs"]
    return dict(eval_return_mean=float(np.mean(returns)), eval_return_std=float(np.std(returns)),
                eval_return_min=float(np.min(returns)), eval_return_max=float(np.max(returns)),
                eval_length_mean=float(np.mean(lengths)), eval_length_std=float(np.std(lengths)),
                eval_length_min=float(np.min(lengths)), eval_length_max=float(np.max(lengths)))


def pooled_evaluation(results: list[dict]) -> dict:
    """The lanes' `evaluate` results as one evaluation of all their episodes (each lane has the same number):
    the mean of the means, the least min, the greatest max, the std over every episode (each lane's spread
    plus its mean's distance from the pooled one); one lane's as it is."""
    out = {}
    for key in results[0]:
        values = np.array([r[key] for r in results], np.float64)
        if key.endswith("_min"):
            out[key] = float(values.min())
        elif key.endswith("_max"):
            out[key] = float(values.max())
        elif key.endswith("_std"):
            means = np.array([r[key[:-4] + "_mean"] for r in results], np.float64)
            out[key] = float(np.sqrt(np.mean(values ** 2 + (means - means.mean()) ** 2)))
        else:
            out[key] = float(values.mean())
    return out


def reset_seeds(seed: int, kind: int, count: int, n: int) -> list[int]:
    """`n` env seeds (one per env) for a reset of the run of seed `seed`: drawn by NumPy's SeedSequence from
    (seed, kind, count), so runs and lanes of different seeds share no env stream. (seed + i per env, as
    gymnasium spreads one int, gave seeds 0 and 1 at 8 envs 7 of their 8 streams: correlated seeds, a spread
    across seeds too small.) kind 0: training (count: the episodes so far, so a resume draws new episodes, not
    the first ones again); 1: evaluation (count: the env step it is taken at)."""
    return [int(x) for x in np.random.SeedSequence((seed, kind, count)).generate_state(n)]


def env_seeds(cfg: HostConfig, episodes: np.ndarray) -> list[int]:
    """Seeds for the training env's `reset`, env i of lane s (row s·num_envs + i) the i-th of lane s's
    `reset_seeds(seed + s, 0, its episodes so far)`: a lane resets its envs as the run of seed + s would."""
    return [x for s in range(cfg.num_seeds) for x in reset_seeds(cfg.seed + s, 0, int(episodes[s]), cfg.num_envs)]


def check_state(trainer: HostTrainer, env, state: HostState) -> None:
    """Refuse a training env of the wrong size, and a config whose lane_hparams contradict the (restored)
    state: a resume keeps the checkpoint's settings."""
    hc = trainer.cfg
    lanes, n = hc.num_seeds, hc.num_envs
    if getattr(env, "num_envs", lanes * n) != lanes * n:
        raise ValueError(f"the env has {env.num_envs} envs; num_seeds={lanes} x num_envs={n} needs {lanes * n}")
    for k_, values in hc.lane_hparams or ():
        restored = np.asarray(getattr(state.agent.hparams, k_), np.float64).reshape(-1)
        if restored.shape != (lanes,) or not np.allclose(restored, values, rtol=1e-6):
            raise ValueError(f"lane_hparams.{k_}={list(values)} contradicts the state being continued, which has "
                             f"{restored.tolist()}: a resume keeps its run's settings (start a new run_dir instead)")


def run(cfg: dict, trainer: HostTrainer, env, eval_env, run_dir, state: HostState,  # noqa: C901
        buffer_held: bool | None = None) -> None:
    """From `state` (fresh or restored by `tqc_jax.run.run`), the host loop with the on-device trainer's
    run directory: config.yaml (written by the caller),
    metrics.csv at logging points, episodes.csv (one row per finished training episode), TensorBoard,
    orbax checkpoints of the whole HostState (buffer optional), progress bar, learning-curve PNG.

    A resume restores the whole state (agent, buffer, normaliser, counters, keys) and continues the
    episode count and both CSVs, less the rows written after the checkpoint it continues (a run killed hard
    or stopped by a fault writes some; they would be repeated), and TensorBoard's events after it; the host simulators themselves cannot be checkpointed, so the
    episodes running at the checkpoint are dropped and every env starts a fresh episode.

    With lanes (num_seeds > 1), episodes.csv has a `seed` column and numbers each seed's episodes on
    their own; metrics.csv has each lane's evaluation and learner metrics (`eval_return_mean_s<seed>`,
    `critic_loss_s<seed>`, ...) and under the plain names the learner metrics' mean over lanes and the evaluation
    of all lanes' episodes together (`pooled_evaluation`); a stop rule (max_episodes, solved_return) waits for every lane to have met it
    (solved_return at some episode: a lane that fell back since counts as stopped, as its own run would have).
    """
    import time
    from pathlib import Path

    from tqc_jax import checkpoint
    from tqc_jax.run import (_append_csv, _check_finite, plot_learning_curve, _Progress, _scalars, _steps_at_most,
                             _say, _tensorboard, DeferredInterrupt, drop_rows_after, resume_refill_steps,
                             last_wall_s, interrupt_point, save_on_interrupt, save_state, check_learned_state, save_after_failure)

    run_dir = Path(run_dir)
    hc = trainer.cfg
    lanes, n = hc.num_seeds, hc.num_envs
    check_state(trainer, env, state)
    lane_steps = np.asarray(state.env_steps, np.int64).reshape(lanes).copy()  # valid transitions per lane
    lane_episodes = np.asarray(state.episodes, np.int64).reshape(lanes).copy()
    env_steps, updates = int(lane_steps.min()), int(state.updates)  # the schedule follows the slowest lane
    credit = float(state.update_credit)
    key = state.key
    agent_state, buffer_state, stats = state.agent, state.buffer, state.obs_stats
    # rows in each lane's buffer (saturating at capacity): env steps less the next-step reset steps, and with
    # n_step > 1 less each window's filling steps (the gate that waits for one batch counts these)
    lane_rows = np.asarray(buffer_state.size, np.int64).reshape(lanes).copy()
    csv_path, episodes_path = run_dir / "metrics.csv", run_dir / "episodes.csv"
    resumed_at = env_steps if cfg.get("resume") else None
    if resumed_at is not None:  # rows written after the checkpoint (a hard kill, a fault) would be repeated
        dropped = (drop_rows_after(csv_path, _steps_at_most(resumed_at)),
                   drop_rows_after(episodes_path, lambda r: int(r["episode"]) <= lane_episodes[
                       int(r["seed"]) - hc.seed if lanes > 1 else 0]))
        if any(dropped):
            print(f"resume: dropped {dropped[0]} metrics rows and {dropped[1]} episodes written after the "
                  f"checkpoint at env step {resumed_at}", flush=True)
    recent: list[list[float]] = [[] for _ in range(lanes)]
    solved = [False] * lanes  # the lane's last-10 mean has reached solved_return (its own run would have stopped)

    def add_return(s: int, value: float) -> None:
        recent[s] = (recent[s] + [value])[-10:]
        if hc.solved_return is not None and len(recent[s]) == 10 and np.mean(recent[s]) >= hc.solved_return:
            solved[s] = True

    if episodes_path.exists():  # a resumed run: the last-10 means (and lanes solved) continue from the file
        import csv

        for r in csv.DictReader(episodes_path.open()):
            add_return(int(r["seed"]) - hc.seed if lanes > 1 else 0, float(r["return"]))

    def lanes_done(rule) -> bool:
        return all(rule(s) for s in range(lanes))

    def lane_stopped(s: int) -> bool:
        """Lane s has met a stop rule: max_episodes, or solved_return at some episode so far (lanes that met it
        train on, vmapped with the rest, until every lane has)."""
        return (hc.max_episodes is not None and lane_episodes[s] >= hc.max_episodes) or solved[s]

    def stop_rule() -> bool:
        return (hc.max_episodes is not None or hc.solved_return is not None) and lanes_done(lane_stopped)

    if resumed_at is not None and stop_rule():  # it ended on its stop rule: before anything is written
        print(f"resume: the run is complete (it stopped on its stop rule at env step {env_steps:,}: max_episodes="
              f"{hc.max_episodes}, solved_return={hc.solved_return}); raise max_episodes or solved_return to train "
              f"on", flush=True)
        for e in (env, eval_env):
            try:
                e.close()
            except Exception as err:  # noqa: BLE001 - the run's outcome is that it is complete
                _say(f"closing {getattr(e, 'env_id', 'the env')}: {type(err).__name__}: {err}")
        return

    writer = _tensorboard(run_dir / "tb", resumed_at)
    eval_every = int(cfg.get("eval_every", 10_000))
    checkpoint_every = int(cfg.get("checkpoint_every", 50_000))
    next_eval = (env_steps // eval_every + 1) * eval_every
    next_checkpoint = (env_steps // checkpoint_every + 1) * checkpoint_every
    learning_starts = hc.learning_starts
    # a resume without its buffer: no update before the buffer again holds as many transitions as it did
    if buffer_held is None:  # a caller's own state: a buffer holding rows is taken for the checkpoint's
        buffer_held = int(np.max(np.asarray(buffer_state.size))) > 0
    refill = resume_refill_steps(cfg, env_steps, buffer_held, hc.buffer_capacity)
    refilled_at = env_steps + refill
    if refill:
        print(f"resume: the checkpoint holds no replay buffer; {refill:,} env steps refill it before updates "
              f"resume (resume_refill_steps); a run resumed without its buffer does not go on as it was (README)",
              flush=True)
    seeds = [hc.seed + s for s in range(lanes)]
    print(f"run_dir {run_dir}: host loop, {n} x {env.env_id}" + (f" in each of {lanes} lanes (seeds {seeds[0]}.."
          f"{seeds[-1]})" if lanes > 1 else "") + f", utd {hc.utd} ({hc.updates_per_call} updates per call"
          + (f", a call every {hc.updates_per_call / (hc.utd * n):.3g} vector steps on average"
             if abs(hc.updates_per_call / (hc.utd * n) - 1) > 1e-9 else "")
          + (f"; scan mode: {hc.host_scan_steps} vector steps per call" if hc.host_scan_steps else "") + "), "
          f"batch sizes {list(hc.batch_sizes)}, replay ratio (updates x batch / new transitions) "
          + " to ".join(f"{hc.utd * b:.2f}" for b in sorted({hc.batch_sizes[0], hc.batch_sizes[-1]}))
          + (f", per-lane settings {dict(hc.lane_hparams)}" if hc.lane_hparams else ""), flush=True)
    progress = _Progress(hc.total_env_steps, env_steps) if cfg.get("progress", True) else None
    # resumed: the clock goes on from the last row's wall_s, or from where an interrupt stopped it (so episodes.csv's
    # wall_s, written between rows, never runs backwards)
    resumed_from = checkpoint.latest(run_dir / "checkpoints") if resumed_at is not None else None
    t0 = time.time() - interrupt_point(resumed_from[1] if resumed_from and resumed_from[0] == resumed_at else None,
                                       resumed_at).get("wall_s", last_wall_s(csv_path))
    last_eval, metrics = float("nan"), {}

    def check_finite(name: str, values: np.ndarray, at_steps: Callable[[], np.ndarray], source: str = "") -> None:
        """Stop, naming the env step (the failing lane's own count, `at_steps()`: worked out only on a failure) and
        the quantity, on a value that is not finite: before it is stored, normalised or checkpointed."""
        finite = np.isfinite(values).reshape(lanes * n, -1).all(axis=1)
        if finite.all():
            return
        from tqc_jax.run import NonFiniteError

        bad_lanes = sorted({int(i) // n for i in np.flatnonzero(~finite)})
        steps_now = at_steps()
        at = min(int(steps_now[s]) for s in bad_lanes)
        raise NonFiniteError(f"non-finite {name} {source}at env step {at}" + (
            f" in the lanes of seeds {[seeds[s] for s in bad_lanes]}" if lanes > 1 else "") + "; the run stopped")

    obs = env.reset(seed=env_seeds(hc, lane_episodes))
    check_finite("observation", obs, lambda: lane_steps, "from the reset ")  # the first rows' obs, and the normaliser's
    if lanes == 1:
        key, act_key = jax.random.split(key)
    else:  # each lane's key split as its own run's is
        keys = jax.vmap(jax.random.split)(key)
        key, act_key = keys[:, 0], keys[:, 1]
    action = np.asarray(trainer.first_action(agent_state.actor_params, stats, jnp.asarray(obs), act_key,
                                             env_steps < hc.warmup_steps))
    carry = (agent_state, buffer_state, stats, key)
    packed = np.empty((lanes * n, trainer.packed_width), np.float32)
    nstep = None
    if hc.n_step > 1:  # each env row's gamma: its lane's (lane_hparams) or the config's
        gamma = np.repeat(np.atleast_1d(np.asarray(agent_state.hparams.gamma, np.float64)), n)  # (lanes · n,)
        nstep = NStepPacker(hc.n_step, lanes * n, env.observation_size, env.action_size, gamma)
    # where a vector step's wall time goes, summed since the last metrics row (written there as shares):
    # the host simulators, handing the jitted step to the device, and waiting for the action back
    phase = dict(t_env=0.0, t_dispatch=0.0, t_wait=0.0)
    t_row = time.perf_counter()

    def compiled_programs() -> int:
        """The loop's programs compiled so far: one per batch size used (per mode), plus the store-only step
        before learning starts (the TQC+ schedule's compile count, reported in every metrics row and at the end)."""
        return (sum(trainer.compiled_programs().values()) + trainer.store_programs()
                + (sum(trainer.scan_programs().values()) if trainer.scan is not None else 0))

    def counters(values: np.ndarray) -> jax.Array:
        return jnp.asarray(values[0] if lanes == 1 else values, jnp.int32)

    def current_state() -> tuple[int, HostState]:
        """(env steps, the whole HostState) as of the last completed vector step: what a checkpoint holds."""
        agent_state, buffer_state, stats, key = carry
        return env_steps, HostState(agent_state, buffer_state, stats, key, counters(lane_steps),
                                    jnp.asarray(updates, jnp.int32), counters(lane_episodes),
                                    jnp.asarray(credit, jnp.float32))

    import os
    import threading

    affinity = thread_affinities() if resolve_pin(hc.pin_thread) else None
    pinned = None
    if affinity is not None:
        pinned = pin_main_thread()
        print(f"pin_thread: the loop's thread on core {pinned['main']}, JAX's threads on the other "
              f"{len(pinned['others'])}", flush=True)

    def learning_gate(batch_size: int) -> bool:
        """Whether updates may run after this vector step: env steps past learning_starts (null: the buffer
        holds one batch, as TQC+ starts), at least one stored row (an n-step window stores none while it
        fills, and an empty buffer's samples are NaN), and a resume's refill done."""
        rows = int(lane_rows.min())
        started = env_steps >= learning_starts if learning_starts is not None else rows >= batch_size
        return started and rows > 0 and env_steps >= refilled_at

    def env_part(action: np.ndarray) -> tuple[dict, bool, int]:
        """One vector step on the host: the envs, the step's rows into `packed`, the counters and the update
        credit. Returns (the env step, whether this step learns, the batch size it learns at)."""
        nonlocal env_steps, credit
        t_a = time.perf_counter()
        step = env.step(action)
        with np.errstate(over="ignore"):  # the reward as the buffer stores it: times reward_scale, in float32
            stored_reward = np.asarray(step["reward"] * hc.reward_scale, np.float32)
        # on a failure: the env step this vector step completes, counted as each lane's own episodes.csv counts it
        completes = lambda: lane_steps + step["valid"].reshape(lanes, n).sum(axis=1)  # noqa: E731
        for name, values in (("reward", stored_reward), ("observation", step["next_obs"])):  # before anything is stored
            check_finite(name, values, completes)
        if nstep is None:
            fill_packed(packed, obs, action, step, hc.reward_scale)
        else:
            nstep.fill(packed, obs, action, step, hc.reward_scale)
        phase["t_env"] += time.perf_counter() - t_a
        stored_per_lane = step["valid"].reshape(lanes, n).sum(axis=1)
        lane_steps[:] += stored_per_lane
        env_steps = int(lane_steps.min())
        kept = packed[:, trainer.row_size].reshape(lanes, n).sum(axis=1).astype(np.int64)  # the keep-mask column
        lane_rows[:] = np.minimum(lane_rows + kept, hc.buffer_capacity)
        stored = float(stored_per_lane.mean()) if lanes > 1 else int(stored_per_lane[0])
        batch_size = hc.batch_size_at(updates)
        ready = learning_gate(batch_size)
        if ready:
            credit += hc.utd * stored
        learn_now = ready and credit >= hc.updates_per_call
        if learn_now:
            credit -= hc.updates_per_call
        return step, learn_now, batch_size

    def record_episodes(step: dict) -> None:
        """The step's finished training episodes into episodes.csv and the last-10 means; the obs moves on."""
        nonlocal obs
        ended = np.flatnonzero(step["terminated"] | step["truncated"])  # env order, as episode_returns
        for i, r, length in zip(ended, step["episode_returns"], step["episode_lengths"]):
            s = int(i) // n
            lane_episodes[s] += 1
            add_return(s, float(r))
            _append_csv(episodes_path, {**({"seed": seeds[s]} if lanes > 1 else {}),
                                        "episode": int(lane_episodes[s]), "env_steps": int(lane_steps[s]),
                                        "return": float(r), "length": int(length),
                                        # blank before 10 episodes: "episodes to reach X" reads off it
                                        "return_mean_last_10": float(np.mean(recent[s])) if len(recent[s]) == 10 else "",
                                        "wall_s": time.time() - t0})
        obs = step["next_obs"]

    def log_due(stop: bool) -> bool:
        return env_steps >= next_eval or env_steps >= next_checkpoint or env_steps >= hc.total_env_steps or stop

    def log_point(stop: bool) -> None:
        """The metrics row (evaluation, CSV, TensorBoard) and the checkpoint due after the last vector step."""
        nonlocal phase, next_checkpoint, t_row
        finished = env_steps >= hc.total_env_steps or stop
        if lanes > 1:  # the mean over lanes, and each lane's own (lanes of their own settings: lane_hparams)
            host = {k_: np.asarray(v) for k_, v in jax.device_get(metrics).items()}  # one transfer for all of them
            row = _scalars({k_: np.mean(v, axis=0) for k_, v in host.items()})
            row.update({f"{name}_s{seeds[s]}": x for s in range(lanes)  # dropped_per_critic_0_s3, as eval's _s3
                        for name, x in _scalars({k_: v[s] for k_, v in host.items()}).items()})
        else:
            row = _scalars(metrics)
        row = {**row, "env_steps": env_steps, "updates": updates,
               "episodes": int(lane_episodes.sum()), "batch_size": hc.batch_size_at(updates),
               "replay_ratio": hc.utd * hc.batch_size_at(updates),  # updates x batch / stored transitions, now
               "compiled_programs": compiled_programs(), "wall_s": time.time() - t0}
        span = max(time.perf_counter() - t_row, 1e-9)
        row.update({f"{name[2:]}_share": value / span for name, value in phase.items()})
        phase = dict.fromkeys(phase, 0.0)
        if lanes > 1:  # name the lanes where a loss went non-finite (the lanes' mean shows only that one did)
            from tqc_jax.run import NonFiniteError

            for k_ in [k_ for k_ in ("critic_loss", "actor_loss", "alpha_loss", "mean_q") if k_ in host]:
                values = host[k_].astype(np.float64).reshape(lanes, -1)
                bad = [seeds[s] for s in range(lanes) if not np.all(np.isfinite(values[s]))]
                if bad:
                    raise NonFiniteError(f"non-finite {k_} at env step {env_steps} in the lanes of seeds "
                                         f"{bad}; the run stopped")
        _check_finite(env_steps, row, obs)
        check_learned_state(env_steps, current_state()[1], seeds, hc.normalize_obs)
        checkpoint_due = env_steps >= next_checkpoint or finished
        try:
            eval_ended = write_row(row, finished)
        except KeyboardInterrupt:  # an interrupt: its own checkpoint (the run's handlers)
            raise
        except BaseException as err:  # an evaluation or a row that failed does not cost the checkpoint due
            if isinstance(err, ENDED_WORKER_ERRORS) and interrupt.requested:  # a Ctrl-C that ended the workers
                raise
            if checkpoint_due:
                save_after_failure(run_dir, *current_state(), cfg)
            raise
        if checkpoint_due:
            save_state(run_dir / "checkpoints", *current_state(), cfg)
            next_checkpoint = (env_steps // checkpoint_every + 1) * checkpoint_every
        if progress is not None:
            progress.show(env_steps, last_eval, newline=True)
        t_row = time.perf_counter()  # the shares are of the loop: evaluation and checkpoints left out
        if eval_ended:  # here too where this was the run's last row: the run was interrupted, not finished
            interrupt.check()

    def write_row(row: dict, finished: bool) -> bool:
        """The row's evaluation (if due), CSV line and TensorBoard scalars; whether a Ctrl-C ended the
        evaluation's async workers (the row is then written without it)."""
        nonlocal next_eval, last_eval
        agent_state, _, stats, _ = carry
        eval_ended = False
        failure = None  # an evaluation that failed: raised once the row is written without it
        if env_steps >= next_eval or finished:
            t_e = time.perf_counter()
            try:
                results = [evaluate(trainer, eval_env, lane(agent_state, s, hc), lane(stats, s, hc),
                                    reset_seeds(hc.seed + s, 1, env_steps, eval_env.num_envs),
                                    where=f" in the evaluation at env step {env_steps:,}"
                                    + (f" of the lane of seed {hc.seed + s}" if lanes > 1 else ""))
                           for s in range(lanes)]
            except ENDED_WORKER_ERRORS as err:
                if not interrupt.requested:
                    failure = err
                # the Ctrl-C ended the async eval workers: the row is kept without its evaluation, as a sync run's
                # row (its evaluation ends before the loop reads the signal), and the run stops after the row
                eval_ended = True
            except Exception as err:  # noqa: BLE001 - out of memory, say: raised below once the row is safe
                failure, eval_ended = err, True
            if failure is not None:
                eval_ended = False
            elif not eval_ended:
                row["eval_s"] = time.perf_counter() - t_e  # after this row's wall_s: it counts in the next row's span
                row.update(pooled_evaluation(results))
                if lanes > 1:
                    row.update({f"{k_}_s{seeds[s]}": v for s, r_ in enumerate(results) for k_, v in r_.items()})
                last_eval = row["eval_return_mean"]
            next_eval = (env_steps // eval_every + 1) * eval_every
        _append_csv(csv_path, row)
        if writer is not None:
            for k_, v in row.items():
                if math.isfinite(v):
                    writer.add_scalar(k_, v, env_steps)
            writer.flush()
        if failure is not None:  # the row (without its evaluation) is written; the caller saves the checkpoint due
            raise failure
        return eval_ended

    def report_stop() -> None:
        def why(s: int) -> str:
            return "solved_return reached" if solved[s] else "max_episodes reached"

        reasons = {why(s) for s in range(lanes)}
        print(f"stopped at {int(lane_episodes.sum())} episodes, {env_steps} env steps: "
              + (reasons.pop() if len(reasons) == 1 else "; ".join(f"seed {seeds[s]} {why(s)}" for s in range(lanes)))
              + (f" (means of each lane's last {min(len(r_) for r_ in recent)}+ episode returns: "
                 f"{', '.join(f'{np.mean(r_):.1f}' for r_ in recent)})" if hc.solved_return is not None and all(recent)
                 else ""), flush=True)

    # scan mode: the host's part of each vector step, called from inside the jitted scan (io_callback)
    chunk: dict = dict(batch_size=0, done=True, error=None, stop=False)
    noop_rows, noop_flags = np.zeros_like(packed), np.zeros(3, np.int32)  # mask column 0: nothing is stored
    callback_threads: set[int] = set()

    def host_part(action_in) -> tuple[np.ndarray, np.ndarray]:
        """One vector step for the scan: (the packed rows, flags (active, learn, random)). Once the chunk
        is done (a metrics row or a checkpoint is due, a stop rule holds, the batch size would change, an
        interrupt was asked for, or the host failed) every further step of the chunk is a no-op."""
        nonlocal updates
        if chunk["done"]:
            return noop_rows, noop_flags
        if pinned is not None:  # the runtime thread calling back gets the loop's core, idle while the chunk
            tid = threading.get_native_id()  # runs; its own cores come back after the run
            if tid not in callback_threads:
                callback_threads.add(tid)
                affinity.setdefault(tid, os.sched_getaffinity(0))
                os.sched_setaffinity(0, {pinned["main"]})
        try:
            if (interrupt.requested or env_steps >= hc.total_env_steps
                    or hc.batch_size_at(updates) != chunk["batch_size"]):
                chunk["done"] = True
                return noop_rows, noop_flags
            step, learn_now, _ = env_part(np.asarray(action_in, np.float32))
            rows = packed.copy()
            if learn_now:
                updates += hc.updates_per_call
            record_episodes(step)
            if progress is not None and progress.due():
                progress.show(env_steps, last_eval)
            chunk["stop"] = stop_rule()
            chunk["done"] = log_due(chunk["stop"])
            return rows, np.array([1, int(learn_now), int(env_steps < hc.warmup_steps)], np.int32)
        except BaseException as err:  # noqa: BLE001 - raised again after the chunk, where the state is whole
            chunk["error"], chunk["done"] = err, True
            return noop_rows, noop_flags

    def chunk_fits() -> bool:
        """Whether learning has started (`learning_gate`) and a whole chunk runs before the next metrics row, checkpoint, end
        of the run or batch-size change can fall due. A chunk cut short still runs its remaining steps as no-ops, updates computed
        and dropped (the program's length is fixed), so a chunk that would be cut is run step by step
        instead: the same steps and results, no update wasted. A vector step stores at most `num_envs`
        rows per lane (fewer at a reset step) and adds at most `updates_per_call` updates; only a stop rule
        (max_episodes, solved_return) or an interrupt still ends a chunk early."""
        k_steps, n_envs = hc.host_scan_steps, hc.num_envs
        gap = min(next_eval, next_checkpoint, hc.total_env_steps) - env_steps
        # before learning starts (and while a resume refills the buffer) no step keeps its updates: step by
        # step runs the store-only program there, where a chunk would compute every step's updates and drop them
        return (learning_gate(hc.batch_size_at(updates)) and gap > (k_steps - 1) * n_envs
                and hc.batch_size_at(updates + k_steps * hc.updates_per_call) == hc.batch_size_at(updates))

    def one_step() -> tuple[Any, bool]:
        """One vector step, one jitted call (step by step): (the action on the device, whether a stop rule
        ended the run)."""
        nonlocal carry, updates, metrics, action
        step, learn_now, batch_size = env_part(action)
        t_b = time.perf_counter()
        carry, action_dev, step_metrics = trainer.step(carry, packed, env_steps < hc.warmup_steps, learn_now,
                                                       batch_size)
        if ASYNC_ACTION_COPY:  # the action's device→host copy queued behind the step now, not at the fetch
            action_dev.copy_to_host_async()
        phase["t_dispatch"] += time.perf_counter() - t_b
        if learn_now:
            updates += hc.updates_per_call
            metrics = step_metrics
        record_episodes(step)
        t_b = time.perf_counter()
        action = np.asarray(action_dev)  # the one device→host transfer of the step
        phase["t_wait"] += time.perf_counter() - t_b
        if progress is not None and progress.due():
            progress.show(env_steps, last_eval)
        stop = stop_rule()
        if log_due(stop):
            log_point(stop)
        if stop:
            report_stop()
        return action_dev, stop

    def run_scan_mode() -> None:
        """Chunks of `host_scan_steps` vector steps, one call each, until the run ends; between chunks the
        same metrics rows, evaluations, checkpoints and stop rules as step by step. Where a chunk would be
        cut short by a row, checkpoint, the end or a batch-size change, the steps up to it go step by step."""
        nonlocal carry, metrics, action
        action_dev = jnp.asarray(action)
        while env_steps < hc.total_env_steps:
            interrupt.check()  # between chunks, where the carry and the counters agree
            if not chunk_fits():
                action = np.asarray(action_dev)
                action_dev, stop = one_step()
                if stop:
                    return
                continue
            chunk.update(batch_size=hc.batch_size_at(updates), done=False, error=None, stop=False)
            env_before, t_b = phase["t_env"], time.perf_counter()
            carry, action_dev, stacked_at, learned = trainer.scan(carry, action_dev, chunk["batch_size"], host_part)
            t_c = time.perf_counter()
            learned = np.asarray(learned)  # waits for the chunk: its host parts ran meanwhile
            outside_env = max(time.perf_counter() - t_b - (phase["t_env"] - env_before), 0.0)
            dispatch = min(t_c - t_b, outside_env)  # on the CPU backend the chunk runs inside the call
            phase["t_dispatch"] += dispatch
            phase["t_wait"] += outside_env - dispatch
            if chunk["error"] is not None:
                raise chunk["error"]
            done = np.flatnonzero(learned)
            if done.size:
                metrics = stacked_at(int(done[-1]))  # the chunk's last learning step's, as step by step
            if log_due(chunk["stop"]):
                log_point(chunk["stop"])
            if chunk["stop"]:
                report_stop()
                return

    def run_step_mode() -> None:
        """One jitted call per vector step until the run ends."""
        while env_steps < hc.total_env_steps:
            interrupt.check()  # between vector steps, where the carry and the counters agree
            if one_step()[1]:
                return

    interrupt = DeferredInterrupt().install()
    try:
        if trainer.scan is not None:  # scan mode: host_scan_steps vector steps per call
            run_scan_mode()
        else:
            run_step_mode()
    except KeyboardInterrupt:  # the clock saved with the checkpoint (a resume's goes on from it): before the save
        save_on_interrupt(run_dir, current_state, cfg, hc.normalize_obs, {"wall_s": time.time() - t0})
        raise
    except ENDED_WORKER_ERRORS as err:
        stopped_at = time.time()
        if not interrupt.requested:
            raise
        # a terminal's Ctrl-C reaches the async env workers too: one that ended fails the env call under way
        # (a KeyboardInterrupt from its pipe, or a BrokenPipeError where it had ended before the call), in
        # training or in an evaluation; the env steps are never inside a call that donates the state. Any
        # other error (a NonFiniteError, say) is raised as it is, and no checkpoint is written for it
        _say(f"\ninterrupt: stopping here with a checkpoint (the env workers it reached ended first: "
             f"{type(err).__name__}: {err})")
        save_on_interrupt(run_dir, current_state, cfg, hc.normalize_obs, {"wall_s": stopped_at - t0})
        raise KeyboardInterrupt from err
    finally:  # the host simulators' worker processes end with the run, however it ends
        interrupt.restore()
        if affinity is not None:  # every thread's cores as before the run; one started meanwhile (it inherited
            # its creator's pinned set) gets the loop thread's cores from before the run
            main = affinity[threading.get_native_id()]
            for tid in {*affinity, *(int(t) for t in os.listdir("/proc/self/task"))}:
                try:
                    os.sched_setaffinity(tid, affinity.get(tid, main))
                except OSError:  # a thread that ended meanwhile
                    pass
        if writer is not None:
            writer.close()
        for e in (env, eval_env):  # after a terminal's Ctrl-C the async workers are gone: closing may fail
            try:
                e.close()
            except Exception as err:  # noqa: BLE001 - must not replace the run's own outcome
                _say(f"closing {getattr(e, 'env_id', 'the env')}: {type(err).__name__}: {err}")
        plot_learning_curve(csv_path, run_dir / "learning_curve.png", cfg)  # also of a run stopped early
    print(f"compiled {compiled_programs()} programs (batch sizes used: {trainer.compiled_batch_sizes()})", flush=True)
