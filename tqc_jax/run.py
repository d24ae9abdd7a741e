"""`python -m tqc_jax.run env=ant algo=tqc num_envs=4096 seed=3`: train on device, write a run directory.

The run directory holds config.yaml (resolved), metrics.csv, TensorBoard events (tb/), orbax
checkpoints of the whole training state (checkpoints/step_N) and the policy of the newest one, the final
policy once the run ends (policy/step_N and policy.json: the actor's parameters and the normaliser, which
`tqc_jax.load_policy(run_dir)` reads without an env or a checkpoint). `resume=RUN_DIR` continues the newest
checkpoint of a run.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import itertools
import json
import logging
import math
import os
import re
import shutil
import sys
import time
from concurrent.futures import Future
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import gym_envs
from tqc_jax import buffer, checkpoint, host_loop
from tqc_jax.agent import HParams
from tqc_jax.host_loop import HostConfig, make_host_trainer
from tqc_jax.config import SACConfig, TQCConfig
from tqc_jax.sac import make_sac
from tqc_jax.tqc import make_tqc
from tqc_jax.train import (BackgroundEvaluator, RunningStats, TrainConfig, auto_eval_shards, compile_concurrently,
                           make_trainer, ready)

_TQC_ONLY = {"n_quantiles", "n_dropped_per_critic", "huber_kappa", "truncate_actor"}


class NonFiniteError(RuntimeError):
    """Training produced a NaN or inf; the message names the step and the quantity."""


def check_evaluation(result: dict, step: int | None = None) -> dict:
    """An evaluation's statistics without its `eval_nonfinite_envs` (the on-device trainer's count of eval envs
    whose reset or first episode gave a non-finite observation or reward); NonFiniteError where it is not 0."""
    result = dict(result)
    bad = int(result.pop("eval_nonfinite_envs", 0))
    if bad:
        at = "" if step is None else f" at env step {int(step):,}"
        raise NonFiniteError(f"non-finite observation or reward in the evaluation{at}: {bad} of the eval envs gave "
                             f"one in their reset or first episode")
    return result


class ConfigError(ValueError):
    """A run refused before it trains: a setting, the run directory or the checkpoint to resume (the message
    names the field, its value and what is allowed). The CLI prints it without a traceback."""


_OWN_SOURCES = tuple(str(Path(__file__).resolve().parents[1] / d) + os.sep for d in ("tqc_jax", "envs"))


def _raised_by_a_check(err: BaseException) -> bool:
    """Whether `err` was raised by this package's own code (a `raise ValueError(...)` of a check), not inside a
    library or a user's env, where a ValueError is a fault whose traceback matters."""
    tb = err.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and str(Path(tb.tb_frame.f_code.co_filename).resolve()).startswith(_OWN_SOURCES)


@contextlib.contextmanager
def _refusals():
    """A ValueError raised inside by one of this package's checks of the run's settings becomes a ConfigError
    with its message; one raised in a library or a user's env code stays as it is (a fault, traceback kept)."""
    try:
        yield
    except ConfigError:
        raise
    except ValueError as err:
        if not _raised_by_a_check(err):
            raise
        raise ConfigError(str(err)) from err


def algorithm(cfg: dict) -> tuple[Any, Callable]:
    """(the algorithm's validated config, its `make_agent(config, obs_size, action_size)`) from `cfg['algo']`."""
    algo = dict(cfg["algo"])
    name = algo.pop("name")
    configs = {"tqc": (TQCConfig, make_tqc), "sac": (SACConfig, make_sac)}
    if name not in configs:
        raise ValueError(f"algo.name={name!r} is invalid: must be one of {sorted(configs)}")
    config_cls, make_agent = configs[name]
    fields = {f.name for f in dataclasses.fields(config_cls)}
    unknown = set(algo) - fields - (_TQC_ONLY if name == "sac" else set())
    if unknown:
        raise ValueError(f"algo has unknown keys {sorted(unknown)} for {name}; allowed: {sorted(fields)}")
    try:
        return config_cls(**{k: v for k, v in algo.items() if k in fields}), make_agent
    except ValueError as err:  # the dataclass names its field; on the command line it is algo.<field>
        raise ValueError(f"algo.{err}") from None


def loop_configs(cfg: Any, training: bool = True) -> tuple[Any, Callable, Any]:
    """What `build` checks and makes before any env or program: (the algo config, its make_agent, the loop's
    config: TrainConfig on device, HostConfig for gymnasium), each bad value named. A sweep (`-m`) runs this,
    with `check_run_settings`, on every point before its first job (`check_sweep`). `training=False` (a finished
    run loaded to evaluate, perhaps with episodes of another length): what only training needs goes unchecked
    (n_step against the episode's length)."""
    cfg = _as_dict(cfg)
    envs.check_name(cfg["env"]["name"])  # before either loop's settings: a typo must not be blamed on them
    eval_envs = cfg.get("eval_envs", 16)
    if isinstance(eval_envs, bool) or not isinstance(eval_envs, int) or eval_envs < 1:
        raise ValueError(f"eval_envs={eval_envs!r} is invalid: must be an integer >= 1 (episodes per evaluation)")
    algo_cfg, make_agent = algorithm(cfg)
    env_cfg = cfg["env"]
    if gym_envs.is_gym(env_cfg["name"]):
        _refuse_other_loops_keys(cfg, TrainConfig, HostConfig, "gymnasium (host) environments")
        for key, default in (("eval_device", None), ("eval_shards", "auto")):
            if cfg.get(key, default) != default:
                raise ValueError(f"{key}={cfg[key]!r} does not apply to gymnasium (host) environments: their "
                                 f"evaluation steps host simulators already; leave it "
                                 f"{'null' if default is None else default}")
        host_fields = {f.name for f in dataclasses.fields(HostConfig)}
        host_cfg = HostConfig(**{k: cfg[k] for k in host_fields if k in cfg})
        host_loop.check_lane_hparams(host_cfg, algo_cfg)
        gym_envs.check_options(env_cfg.get("vectorization", "sync"), env_cfg.get("episode_length"),
                               env_cfg.get("fall_reward"), env_cfg.get("action_repeat", 1))  # a sweep's points too
        limit = gym_envs.time_limit(env_cfg["name"], env_cfg.get("id"), env_cfg.get("episode_length"),
                                    env_cfg.get("action_repeat", 1))
        if training and limit is not None and host_cfg.n_step > limit:  # known without an env (a sweep's points)
            raise ValueError(f"n_step={host_cfg.n_step} is invalid: must be <= the episode's time limit {limit} "
                             "in agent steps (env.episode_length, else the gymnasium id's max_episode_steps, in "
                             "simulator steps, over env.action_repeat)")
        return algo_cfg, make_agent, host_cfg
    _refuse_other_loops_keys(cfg, HostConfig, TrainConfig, "on-device (JAX) environments")
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    train_cfg = TrainConfig(**{k: cfg[k] for k in train_fields if k in cfg})
    for key in ("episode_length", "action_repeat"):  # before they are computed with: envs.make checks them after
        value = env_cfg.get(key, 1)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"env.{key}={value!r} is invalid: must be an integer >= 1")
    agent_steps = -(-env_cfg["episode_length"] // env_cfg.get("action_repeat", 1))  # as EpisodeWrapper counts
    if training and train_cfg.n_step > agent_steps:
        raise ValueError(f"n_step={train_cfg.n_step} is invalid: must be <= the {agent_steps} agent steps of an "
                         f"episode (env.episode_length={env_cfg['episode_length']} simulator steps, env.action_repeat="
                         f"{env_cfg.get('action_repeat', 1)}): a return cannot span more steps than an episode has")
    return algo_cfg, make_agent, train_cfg


def build(cfg: Any, train_env: bool = True):
    """(trainer, train config, training env) from a resolved Hydra/OmegaConf config (or a plain dict).
    `train_env=False` (loading a policy, evaluating): a gymnasium run's training vector env, num_envs x
    num_seeds simulators (processes where async), is not made, and None comes back in its place; an
    on-device env is made either way (it allocates nothing until reset, and its shapes are the state's)."""
    cfg = _as_dict(cfg)
    algo_cfg, make_agent, train_cfg = loop_configs(cfg, training=train_env)
    env_cfg = cfg["env"]
    eval_envs = cfg.get("eval_envs", 16)
    if gym_envs.is_gym(env_cfg["name"]):
        return _build_host(cfg, algo_cfg, make_agent, train_cfg, train_env)
    env_kw = dict(episode_length=env_cfg["episode_length"], backend=env_cfg.get("backend"),
                  action_repeat=env_cfg.get("action_repeat", 1), reset=env_cfg.get("reset", "fresh"),
                  **env_options(env_cfg))
    env = envs.make(env_cfg["name"], train_cfg.num_envs, **env_kw)
    eval_device, shards = eval_placement(cfg.get("eval_device"), cfg.get("eval_shards", "auto"), eval_envs)
    with jax.default_device(eval_device):  # the eval env's arrays where it runs (None: the default device)
        eval_env = envs.make(env_cfg["name"], eval_envs // shards, **env_kw)
    agent = make_agent(algo_cfg, env.observation_size, env.action_size)
    trainer = make_trainer(env, eval_env, agent, train_cfg, eval_episode_length=env.agent_steps,
                           eval_device=eval_device, eval_shards=shards)
    return trainer, train_cfg, env


EVAL_DEVICES = (None, "cpu")


def eval_placement(name: Any, shards: Any, eval_envs: int) -> tuple[jax.Device | None, int]:
    """(device, shards) of the `eval_device` and `eval_shards` settings, validated: eval_device null evaluates on
    the training device, in line; `cpu` on the host's CPU, in a thread beside training (`train.BackgroundEvaluator`).
    The eval env is then built under `jax.default_device(device)` with eval_envs / shards envs."""
    if name not in EVAL_DEVICES:
        raise ValueError(f"eval_device={name!r} is invalid: must be null (the training device, in line) or cpu "
                         "(the host's CPU, in a background thread beside training)")
    device = None if name is None else jax.devices(name)[0]
    return device, _eval_shards(shards, eval_envs, device)


def _eval_shards(value: Any, eval_envs: int, eval_device: jax.Device | None) -> int:
    """`eval_shards`: auto (in line: 1; on the CPU: `train.auto_eval_shards`) or a positive divisor of eval_envs,
    above 1 only with eval_device=cpu."""
    if value == "auto":
        return 1 if eval_device is None else auto_eval_shards(eval_envs, usable_cpus())
    if isinstance(value, bool) or not isinstance(value, int) or value < 1 or eval_envs % value:
        raise ValueError(f"eval_shards={value!r} is invalid: must be auto or a positive divisor of "
                         f"eval_envs={eval_envs}")
    if value > 1 and eval_device is None:
        raise ValueError(f"eval_shards={value!r} needs eval_device=cpu: an evaluation in line runs in one piece")
    return value


def usable_cpus() -> int:
    """The cores this process may run on (its affinity: a cgroup, `taskset` or a scheduler's share), not the
    machine's count."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # no affinity API (macOS, Windows)
        return os.cpu_count() or 1


def env_options(env_cfg: dict) -> dict:
    """The `env` group's keys for the environment itself (Playground's task, the AUV's reward, ...): all
    but the name and what our wrappers take (episode_length, backend, action_repeat, reset)."""
    return {k: v for k, v in env_cfg.items() if k not in ("name", "episode_length", "backend", "action_repeat", "reset")}


def _refuse_other_loops_keys(cfg: dict, other: type, this: type, where: str) -> None:
    """Top-level keys only the other loop reads must keep their defaults (else they would be ignored)."""
    defaults = {f.name: f.default for f in dataclasses.fields(other)}
    mine = {f.name for f in dataclasses.fields(this)}
    for name, default in defaults.items():
        if name not in mine and name in cfg and cfg[name] != default:
            hint = ""
            if other is HostConfig and name in ("utd", "batch_size_start", "batch_growth_updates"):
                hint = ("; where it came from algo=droq or algo=tqc_plus: they are presets of the host loop. On "
                        "device updates_per_step counts updates per vector step (UTD x num_envs), and DroQ's "
                        "pieces are algo.critic_dropout=0.01 algo.critic_layer_norm=true and algo.policy_delay=updates_per_step")
            shown = "null" if default is None else str(default).lower() if isinstance(default, bool) else repr(default)
            raise ValueError(f"{name}={cfg[name]!r} does not apply to {where}; leave it at {shown} "
                             f"(it is a setting of the {'host loop' if other is HostConfig else 'on-device trainer'})"
                             + hint)


def _build_host(cfg: dict, algo_cfg: Any, make_agent: Any, host_cfg: HostConfig, train_env: bool = True):
    """The gymnasium host loop's (trainer, config, env); the trainer carries its eval env's evaluate.
    Without `train_env` the env is None; the sizes are the eval env's (the same id and options)."""
    env_cfg = dict(cfg["env"])
    name = env_cfg.pop("name")
    eval_env = gym_envs.make_gym(name, cfg.get("eval_envs", 16), seed=host_cfg.seed + 1, **env_cfg)
    limit = getattr(eval_env, "time_limit", None)
    if limit is None:  # an evaluation runs each eval env's episode to its end: with a policy that never ends one, never
        print(f"note: env.id={eval_env.env_id!r} has no time limit (max_episode_steps None) and env.episode_length is "
              "null: each evaluation waits for every eval env's episode to end, which a policy that never "
              "terminates never does; set env.episode_length=N to truncate (bootstrapped) after N steps", flush=True)
    env = gym_envs.make_gym(name, host_cfg.num_envs * host_cfg.num_seeds, seed=host_cfg.seed, **env_cfg) \
        if train_env else None
    agent = make_agent(algo_cfg, eval_env.observation_size, eval_env.action_size)
    trainer = make_host_trainer(eval_env.observation_size, eval_env.action_size, agent, host_cfg)

    def evaluate(agent_state, stats, key):  # (`tqc_jax.evaluate`): one SeedSequence seed per eval env, as the
        # loop's evaluations; one int would reset env i with int + i, so the keys of seeds 0 and 1 overlapped
        seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
        return host_loop.evaluate(trainer, eval_env, agent_state, stats,
                                  host_loop.reset_seeds(seed, 1, 0, eval_env.num_envs))

    return trainer._replace(evaluate=evaluate, eval_env=eval_env), host_cfg, env


def _as_dict(cfg: Any) -> dict:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:
        pass
    return dict(cfg)


def _free_memory_bytes() -> tuple[int | None, str]:
    """Free memory where the buffer will live: the accelerator's (memory_stats), else the host's RAM."""
    device = jax.devices()[0]
    stats = device.memory_stats() or {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0)), f"{device.platform} device memory"
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "host memory"
    except (ValueError, OSError, AttributeError):  # no sysconf: nothing to check against
        return None, "memory"


def _check_buffer_fits(train_cfg: TrainConfig, obs_size: int, action_size: int) -> None:
    """Refuse, before anything is allocated, a replay buffer that would not fit (80% of what is free)."""
    example = (np.zeros(obs_size), np.zeros(action_size), np.zeros(()), np.zeros(()), np.zeros(obs_size))
    lanes = getattr(train_cfg, "num_seeds", 1)  # the host loop's lanes: one buffer each
    need = buffer.size_bytes(train_cfg.buffer_capacity, example) * lanes
    free, where = _free_memory_bytes()
    if free is not None and need > 0.8 * free:
        raise ValueError(
            f"buffer_capacity={train_cfg.buffer_capacity} needs {need / 1e9:.2f} GB for the replay buffer"
            + (f"s of num_seeds={lanes} lanes" if lanes > 1 else "")
            + f" ({need // train_cfg.buffer_capacity // lanes} bytes per transition); {free / 1e9:.2f} GB of {where} "
            f"are free and at most 80% may go to the buffer: lower buffer_capacity"
            + (" or num_seeds" if lanes > 1 else "")
        )


def _scalars(metrics: dict) -> dict[str, float]:
    out = {}
    for k, v in metrics.items():
        v = np.asarray(v)
        if v.ndim == 0:
            out[k] = float(v)
        else:
            out.update({f"{k}_{i}": float(x) for i, x in enumerate(v.ravel())})
    return out


class _NonFiniteWatch:
    """Each iteration's `nonfinite_at` (the env step where a reward or an observation first went non-finite in
    it, or -1), kept on the device until the next logging point reads them: no transfer per iteration, and
    a value that went bad between two logging points is still named with its step there."""

    NAMES = ("reward", "observation")

    def __init__(self, fold_every: int = 256):
        self.pending: list[jax.Array] = []
        self.fold_every = fold_every

    def add(self, nonfinite_at: jax.Array) -> None:
        self.pending.append(nonfinite_at)
        if len(self.pending) >= self.fold_every:  # one small program per `fold_every` iterations bounds the list
            self.pending = [_first_nonnegative(jnp.stack(self.pending))]

    def check(self) -> None:
        """Raise NonFiniteError naming the first env step and quantity that went non-finite since the last check."""
        if not self.pending:
            return
        at = np.asarray(_first_nonnegative(jnp.stack(self.pending)))
        self.pending = []
        bad = [(int(s), name) for s, name in zip(at, self.NAMES) if s >= 0]
        if bad:
            step, name = min(bad)
            raise NonFiniteError(f"non-finite {name} at env step {step}; the run stopped")


@jax.jit
def _first_nonnegative(at: jax.Array) -> jax.Array:
    """(k, n) env steps with -1 for none -> (n,): per column the earliest step, -1 where every row has none."""
    big = jnp.iinfo(at.dtype).max
    first = jnp.min(jnp.where(at >= 0, at, big), axis=0)
    return jnp.where(first == big, -1, first)


def _check_finite(step: int, metrics: dict[str, float], obs: Any) -> None:
    for name in ("critic_loss", "actor_loss", "alpha_loss", "mean_q"):
        if name in metrics and not math.isfinite(metrics[name]):
            raise NonFiniteError(f"non-finite {name} ({metrics[name]}) at env step {step}; the run stopped")
    if not np.isfinite(np.asarray(obs)).all():
        raise NonFiniteError(f"non-finite observation at env step {step}; the run stopped")


def use_compilation_cache(path: str | None) -> None:
    """Keep compiled XLA programs in `path` across processes (JAX's persistent compilation cache).

    A seed sweep or a resume then compiles each program once: the programs take the seed and the
    state as arguments, so runs that differ only in those load the first run's executables instead
    of compiling again (tens of seconds per program on a GPU; see BENCHMARKS.md). `None` or ''
    leaves JAX's own setting alone; so does a cache directory the caller already chose.
    """
    if not path or jax.config.jax_compilation_cache_dir:
        return
    path = os.path.expanduser(str(path))
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    import importlib.util

    if importlib.util.find_spec("filelock"):  # a size cap without filelock would turn JAX's cache off
        jax.config.update("jax_compilation_cache_max_size", 4 * 2**30)  # bytes; least recently used go first


def _check_checkpoint_fits(path: Path, template: Any, cfg: dict) -> None:
    """Refuse a checkpoint whose arrays are neither those of a state shaped as `template` (abstract) nor of that
    state less its buffer, naming buffer_capacity where only the buffer's differ: read from the checkpoint's
    metadata, before anything compiles (the restore itself comes after the compile)."""
    full, lean = checkpoint.saved_shapes(template), checkpoint.saved_shapes(template._replace(buffer=None))
    stored = checkpoint.stored_shapes(path)
    if stored in (full, lean):
        return
    buffer_ids = {id(x) for x in jax.tree.leaves(template.buffer)}
    in_buffer = {f"{i:05d}" for i, x in enumerate(jax.tree.leaves(template)) if id(x) in buffer_ids}
    differ = {k for k in set(stored) | set(full) if stored.get(k) != full.get(k)}
    if set(stored) == set(full) and differ <= in_buffer:
        raise ValueError(f"buffer_capacity={cfg.get('buffer_capacity')!r} does not fit checkpoint {path}: it holds the "
                         f"replay buffer at another capacity, so a resume can change buffer_capacity only from a "
                         f"checkpoint saved without its buffer (checkpoint_buffer=false)")
    raise ValueError(f"checkpoint {path} does not match this run's state: it holds {len(stored)} arrays, the state "
                     f"{len(full)} ({len(lean)} without its buffer); it was saved with other settings")


def _check_built_run(cfg: dict, trainer: Any, train_cfg: Any, env: Any, run_dir: Path) -> tuple[int, Path] | None:
    """What is checked once the run is built and before anything compiles or is written (a refused run must
    leave no compile running and no directory): the buffer fits the device; a resume's checkpoint exists, its
    step is within the budget and its arrays fit the state. Returns that checkpoint (step, path), None for a
    fresh run."""
    _check_buffer_fits(train_cfg, env.observation_size, env.action_size)
    resume = cfg.get("resume")
    if not resume:
        return None
    found = checkpoint.latest(run_dir / "checkpoints")
    if found is None:
        raise ValueError(f"resume={resume!r}: no checkpoint in {run_dir / 'checkpoints'}")
    at = found[0]
    # the last step may pass total_env_steps: on device up to a whole iteration; on the host by up to a vector
    # step's rows (its env_steps is the least lane's count, so not a multiple of num_envs where envs reset)
    if isinstance(train_cfg, TrainConfig):
        per = train_cfg.env_steps_per_iteration
        last = math.ceil(train_cfg.total_env_steps / per) * per
    else:
        last = train_cfg.total_env_steps + train_cfg.num_envs * train_cfg.num_seeds - 1
    if at > last:
        raise ValueError(f"resume={resume!r}: its checkpoint is at env step {at:,}, past total_env_steps="
                         f"{train_cfg.total_env_steps:,}; pass a larger total_env_steps to train on")
    _check_checkpoint_fits(found[1], jax.eval_shape(trainer.init, initial_key(train_cfg)), cfg)
    return found


def run(cfg: Any, name: str | None = None, on_run_dir: Callable[[Path], None] | None = None) -> Path:
    """Train as `cfg` says; return the run directory. `name`: added to a default run directory's name (a sweep's
    swept settings, say), as `runs/<env>_<algo>_s<seed>_<date-time>_<name>`. `on_run_dir(run_dir)` is called
    once the checks have passed and the run directory is known (a sweep's record of its jobs).

    Non-finite losses, rewards or observations are checked at every logging point (eval or checkpoint), before
    the checkpoint is written: the run stops with NonFiniteError and the last good checkpoint stays. A reward
    or observation is checked at every env step (on the device, read at the logging point), so the message
    names the env step where it first went non-finite.
    """
    logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs every save at INFO
    cfg = _as_dict(cfg)
    with _refusals():  # the settings' checks (ValueError) raise ConfigError, from here to the checkpoint's
        check_run_settings(cfg)
        use_compilation_cache(cfg.get("compilation_cache"))
        resume = cfg.get("resume")
        run_dir = Path(resume or cfg.get("run_dir") or _new_run_dir(cfg, name))
        made = None if resume or cfg.get("run_dir") else run_dir  # this run's own new (empty) directory
        if not resume and any((run_dir / name).exists() for name in ("metrics.csv", "episodes.csv", "checkpoints")):
            raise ValueError(f"run_dir={str(run_dir)!r} already holds a run (metrics or checkpoints): pass "
                             f"resume={str(run_dir)} to continue it, or choose a new run_dir")
        saved = None  # a resumed run's config.yaml, as a dict
        if resume and (run_dir / "config.yaml").exists():  # a caller's own config as resume_config makes the CLI's:
            from omegaconf import OmegaConf

            saved = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
            cfg = OmegaConf.to_container(OmegaConf.merge(saved, cfg), resolve=True)  # keys it leaves out: the run's
            check_resume_settings(saved, cfg)
    trainer = env = None  # until built: nothing to close
    try:
        with _refusals():
            trainer, train_cfg, env = build(cfg)
            found = _check_built_run(cfg, trainer, train_cfg, env, run_dir)
        if on_run_dir is not None:
            on_run_dir(run_dir)
        if resume and found[0] >= train_cfg.total_env_steps:  # nothing left to train: nothing compiled or written
            print(f"resume={resume}: the run is complete (its checkpoint is at env step {found[0]:,}, total_env_steps="
                  f"{train_cfg.total_env_steps:,}); pass a larger total_env_steps to train on", flush=True)
            close_envs(trainer, env)
            return run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            _write_config(run_dir / "config.yaml", cfg)
        _write_policy_info(run_dir, cfg, train_cfg, env.observation_size, env.action_size)  # a resume's too: an old
        # run's file may predate the policy files, or hold the normalize_obs of a dict run wrongly
        key = initial_key(train_cfg)
        if not isinstance(train_cfg, HostConfig):  # the on-device programs compile at once, not one by one
            trainer = compile_concurrently(trainer, key, wait_for_evaluate=False)  # training need not wait for it
        state = trainer.init(key)
        buffer_held = True  # a fresh run's empty buffer is its own; a resume's is the checkpoint's, if it has one
        if resume:
            buffer_held = holds_buffer(found[1], state)
            state = restore_state(found[1], state)
            if isinstance(train_cfg, HostConfig):
                with _refusals():  # before the config is recorded: a refusal changes nothing
                    host_loop.check_state(trainer, env, state)
            _record_resume_config(run_dir, cfg, found[0], saved)
    except BaseException:  # a gymnasium run's simulators (processes where async) end with the refusal; from
        close_envs(trainer, env)  # host_loop.run on, its own `finally` closes them
        if made is not None and made.is_dir() and not any(made.iterdir()):
            made.rmdir()  # a refused run leaves no directory of its own behind
        raise
    if isinstance(train_cfg, HostConfig):  # gymnasium: the host loop, same run directory
        host_loop.run(cfg, trainer, env, trainer.eval_env, run_dir, state, buffer_held)
        return run_dir
    csv_path = run_dir / "metrics.csv"
    resumed_at = int(state.env_steps) if resume else None
    if resume and (dropped := drop_rows_after(csv_path, _steps_at_most(resumed_at))):
        print(f"resume: dropped {dropped} metrics rows written after the checkpoint at env step {resumed_at}",
              flush=True)
    log = _MetricsLog(csv_path, _tensorboard(run_dir / "tb", resumed_at), trainer.evaluate)
    per_iteration = train_cfg.env_steps_per_iteration
    n_iterations = math.ceil(train_cfg.total_env_steps / per_iteration)
    start_iteration = int(state.env_steps) // per_iteration
    refill = resume_refill_steps(cfg, int(state.env_steps), buffer_held, train_cfg.buffer_capacity)
    refill_iterations = min(math.ceil(refill / per_iteration), max(n_iterations - start_iteration - 1, 0))
    eval_every = max(int(cfg.get("eval_every", 10_000)) // per_iteration, 1)
    checkpoint_every = max(int(cfg.get("checkpoint_every", 50_000)) // per_iteration, 1)
    print(f"run_dir {run_dir}: {n_iterations} iterations of {per_iteration} env steps, "
          f"{train_cfg.updates_per_iteration} updates each (replay ratio {train_cfg.replay_ratio:.2f})", flush=True)
    for line in rounding_notes(cfg, per_iteration):
        print(line, flush=True)
    # a resumed run's wall_s goes on from its last row's, or from where an interrupt stopped the clock
    pending = interrupt_point(found[1] if resume else None, resumed_at)  # and its episodes since the last row
    t0 = time.time() - pending.get("wall_s", last_wall_s(csv_path))
    eval_key = jax.random.key(train_cfg.seed + 1)
    progress = _Progress(train_cfg.total_env_steps, start_iteration * per_iteration) if cfg.get("progress", True) else None
    # per iteration since the last row: (episodes ended, their returns' sum), device scalars; a resume from an
    # interrupt's checkpoint starts from the sums the interrupted run had counted since its last row
    ended = [(pending["episodes_finished"], pending["episode_return_sum"])] if "episodes_finished" in pending else []
    interrupt = DeferredInterrupt().install()
    watch = _NonFiniteWatch()
    try:
        if refill_iterations:  # env steps and buffer writes only; no row, evaluation or checkpoint falls in them
            print(f"resume: the checkpoint holds no replay buffer; {refill_iterations * per_iteration:,} env steps "
                  f"refill it before updates resume (resume_refill_steps); a run resumed without its buffer does not "
                  f"go on as it was (README)", flush=True)
            for _ in range(refill_iterations):  # their episodes count in the next row, as any iteration's do
                interrupt.check()
                state, collected = trainer.collect(state)
                watch.add(collected["nonfinite_at"])
                ended.append((collected["episodes_finished"], collected["episode_return_sum"]))
            start_iteration += refill_iterations
        for it in range(start_iteration, n_iterations):
            interrupt.check()  # between iterations, where `state` is whole
            state, metrics = trainer.iteration(state)
            watch.add(metrics.pop("nonfinite_at"))
            ended.append((metrics.pop("episodes_finished"), metrics.pop("episode_return_sum")))  # no op dispatched
            done_it = it + 1
            if progress is not None and progress.due():  # one small device sync a second at most
                progress.show(int(state.env_steps), log.last_eval)
            if done_it % eval_every == 0 or done_it == n_iterations or done_it % checkpoint_every == 0:
                step = int(state.env_steps)
                row = {**_scalars(metrics), "env_steps": step, "replay_ratio": train_cfg.replay_ratio,
                       "wall_s": time.time() - t0}
                # the row's episodes: all those ended since the last row (not the last iteration's alone, where
                # lockstep episodes, pendulum's or a pool reset's, seldom end); their mean return, else blank
                n_ended, return_sum = np.sum(np.asarray(jax.device_get(ended), np.float64).reshape(-1, 2), axis=0)
                row.update(episodes_finished=int(n_ended),
                           episode_return=return_sum / n_ended if n_ended else float("nan"))
                ended = []
                if not row.get("learning"):  # before learning_starts the updates are dropped: no losses (blank,
                    row = {k: v for k, v in row.items() if k in _ITERATION_KEYS}  # as the host loop's), not 0.0
                watch.check()  # before the losses: a bad reward or observation is the cause a NaN loss follows from
                _check_finite(step, row, state.env_state.obs)
                check_learned_state(step, state, normaliser=train_cfg.normalize_obs)
                evaluation = None
                if done_it % eval_every == 0 or done_it == n_iterations:
                    k = jax.random.fold_in(eval_key, step)  # a function of the step: the same after a resume
                    evaluation = (state.agent, state.obs_stats, k)
                due = done_it % checkpoint_every == 0 or done_it == n_iterations
                try:  # a checkpoint waits for the rows up to its step (their evaluations): a run killed after
                    # it would otherwise lose them for good, as the resume starts after the checkpoint
                    log.add(row, evaluation, wait=due)
                except KeyboardInterrupt:  # a second signal: the interrupt's own checkpoint (below)
                    raise
                except BaseException:  # an evaluation that failed (out of memory, say) does not cost the checkpoint
                    if due:
                        save_after_failure(run_dir, step, state, cfg)
                    raise
                if due:
                    save_state(run_dir / "checkpoints", step, state, cfg)
                if progress is not None:
                    progress.show(step, log.last_eval, newline=True)
    except KeyboardInterrupt:
        stopped_at = time.time()  # the clock a resume goes on from: not the settling's and the save's time
        if _donated(state):
            found = checkpoint.latest(run_dir / "checkpoints")  # a second signal, inside the iteration that took
            _say(f"interrupted inside an iteration (a second signal): the state was handed to it, so nothing is "
                 f"saved; the last checkpoint is {found[1] if found else 'none'}; continue with resume={run_dir}")
            raise
        # a reward or observation gone non-finite since the last logging point must not reach a checkpoint:
        # the run then stops on that (NonFiniteError) and the last periodic checkpoint stays the good one
        watch.check()
        _check_finite(int(state.env_steps), {}, state.env_state.obs)
        # the rows up to here before the checkpoint (a kill after it would lose them for good, the resume starting
        # after it): background evaluations are waited for, and a second signal meanwhile writes the rows
        # without them and still leaves the checkpoint to be saved
        n_ended, return_sum = np.sum(np.asarray(jax.device_get(ended), np.float64).reshape(-1, 2), axis=0)
        since_row = dict(wall_s=stopped_at - t0, episodes_finished=int(n_ended), episode_return_sum=float(return_sum))
        log.settle()
        save_on_interrupt(run_dir, lambda: (int(state.env_steps), state), cfg, train_cfg.normalize_obs, since_row)
        raise
    finally:
        interrupt.restore()
        try:
            log.close()
        finally:  # also of a run stopped early, or by a second signal while the last rows were written
            plot_learning_curve(csv_path, run_dir / "learning_curve.png", cfg)
    return run_dir


def _new_run_dir(cfg: dict, name: str | None = None) -> Path:
    """runs/<env>_<algo>_s<seed>_<date-time>[_<name>] (<env> with `-<task>` for Playground, `-<id>` for env=gym),
    made here: two runs started in the same second (a launcher's
    jobs, a sweep of fast runs) get their own directories (`_2`, `_3`, ...), never one shared. Characters of
    `name` other than letters, digits and `._=-` become `-`."""
    env = cfg["env"]["name"]
    task = cfg["env"].get("task") if env == "playground" else cfg["env"].get("id") if env == "gym" else None
    if task:  # which Playground task / gymnasium id: runs of different ones told apart by name
        env += "-" + re.sub(r"[^A-Za-z0-9.=-]", "-", str(task))[:60]
    base = f"runs/{env}_{cfg['algo']['name']}_s{cfg.get('seed', 0)}_{time.strftime('%Y%m%d-%H%M%S')}"
    if name:
        base += "_" + re.sub(r"[^A-Za-z0-9._=-]", "-", name)[:120]
    for n in itertools.count(1):
        path = Path(base if n == 1 else f"{base}_{n}")
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            path.mkdir()  # atomic: exactly one run makes it
            return path
        except FileExistsError:
            continue


# a metrics row's keys that are not the update's (losses, α, Q): before learning_starts a row has only these
_ITERATION_KEYS = ("env_steps", "learning", "episodes_finished", "episode_return", "buffer_size", "replay_ratio",
                   "wall_s")

# the run's own keys (the loops' settings are checked by TrainConfig / HostConfig, the algorithm's by its config)
_RUN_INTS = (("eval_every", 1), ("checkpoint_every", 1))
_RUN_BOOLS = ("progress", "checkpoint_buffer")


def check_run_settings(cfg: dict, notes: bool = True) -> None:
    """The run-level keys, before anything is built or written: eval_every and checkpoint_every integers >= 1,
    progress and checkpoint_buffer true/false, compilation_cache a path or null, no top-level key the configs do
    not define (a `+key=...` nothing reads), and a note where learning_starts or warmup_steps cover the run (on
    device the last iteration may pass total_env_steps, which the note does not count on), and one naming the
    TQC-only algo keys that an algo=sac run does not read (`notes=False`: the checks without the notes)."""
    from tqc_jax.config import _check_int

    for key, lo in _RUN_INTS:
        if key in cfg:
            _check_int(key, cfg[key], lo)
    for key in _RUN_BOOLS:
        if key in cfg and not isinstance(cfg[key], bool):
            raise ValueError(f"{key}={cfg[key]!r} is invalid: must be true or false")
    resume_refill_steps(cfg, 0, True, 0)  # its value only (a refused resume must record none of its overrides)
    keep = cfg.get("keep_checkpoints")
    if keep is not None and (isinstance(keep, bool) or not isinstance(keep, int) or keep < 1):
        raise ValueError(f"keep_checkpoints={keep!r} is invalid: must be null (keep every checkpoint) or an integer "
                         ">= 1 (the newest K stay)")
    cache = cfg.get("compilation_cache")
    if cache is not None and not isinstance(cache, str):
        raise ValueError(f"compilation_cache={cache!r} is invalid: must be a directory path or null (off)")
    unknown = sorted(set(cfg) - known_keys())
    if unknown:
        raise ValueError(f"unknown top-level keys {unknown}: nothing reads them; the keys are those of "
                         f"configs/config.yaml ({', '.join(sorted(known_keys() - {'env', 'algo'}))})")
    if not notes:  # a sweep's check of its points: each job says its own notes when it runs
        return
    total = cfg.get("total_env_steps")
    for key in ("learning_starts", "warmup_steps"):
        value = cfg.get(key)
        # updates run once env_steps (counted after a step's collection) reach learning_starts; the last step is
        # total_env_steps' (or past it on device); every action is random while env_steps < warmup_steps
        if isinstance(total, int) and isinstance(value, int) and not isinstance(value, bool) and \
                (value > total if key == "learning_starts" else value >= total):
            print(f"note: {key}={value:,} {'>' if key == 'learning_starts' else '>='} total_env_steps={total:,}: "
                  + ("no update will run (the run only collects)" if key == "learning_starts"
                     else "every action of the run is uniformly random"), flush=True)
    algo = cfg.get("algo") or {}
    ignored = sorted(_TQC_ONLY & set(algo)) if algo.get("name") == "sac" else []
    if ignored:  # not an error: the env presets tune them for algo=tqc and stay usable with algo=sac
        print(f"note: algo=sac does not read {', '.join(f'algo.{k}={algo[k]}' for k in ignored)} (settings of TQC's "
              "quantile critics, from the env preset or the command line)", flush=True)


def preset_note(choices: Any, cfg: dict) -> str | None:
    """The note for an env preset tuned for its own algorithm (algo=tqc, or the one its defaults list picks:
    the walkers' tqc_plus) run under another algo preset: the env preset's settings that the run keeps and that
    differ from the chosen algo preset's own (env presets win over algo presets: `algo=sac env=ant` keeps ant's
    LayerNorm critics, 6e-4 learning rates and 3-step returns; `algo=droq env=hopper` its learning rates and
    d = 5; `algo=droq env=bipedal_walker` its 3-step returns), or None. `choices`: Hydra's runtime choices
    (`env`, `algo`: the config group options picked)."""
    from omegaconf import OmegaConf

    env_choice, algo_choice = choices.get("env"), choices.get("algo")
    configs = Path(__file__).resolve().parents[1] / "configs"
    env_file, algo_file = configs / "env" / f"{env_choice}.yaml", configs / "algo" / f"{algo_choice}.yaml"
    if not env_file.is_file() or not algo_file.is_file():
        return None
    preset = OmegaConf.to_container(OmegaConf.load(env_file), resolve=False)
    tuned_for = next((str(d["override /algo"]) for d in preset.get("defaults") or []
                      if isinstance(d, dict) and "override /algo" in d), "tqc")
    if algo_choice in (None, tuned_for):
        return None
    own = OmegaConf.to_container(OmegaConf.load(algo_file), resolve=False)
    if "@package _global_" in algo_file.read_text().split("\n", 1)[0]:  # droq, tqc_plus: algo.* and top-level keys
        own_algo, own_top = own.get("algo") or {}, {k: v for k, v in own.items() if k not in ("algo", "defaults")}
    else:  # sac: the algo group's own keys
        own_algo, own_top = own, {}
    root = OmegaConf.to_container(OmegaConf.load(configs / "config.yaml"), resolve=False)
    unread = _TQC_ONLY if own_algo.get("name") == "sac" else set()  # named by check_run_settings' own note
    run_algo = cfg.get("algo") or {}
    kept = [(f"algo.{k}", v, own_algo[k]) for k, v in (preset.get("algo") or {}).items()
            if k not in unread and k in own_algo and own_algo[k] != v and run_algo.get(k) == v]
    for k, v in preset.items():
        if k in ("env", "algo", "defaults"):
            continue
        mine = own_top.get(k, root.get(k) if k == "n_step" else None)  # n_step: the default 1 where not set
        if (k in own_top or k == "n_step") and mine != v and cfg.get(k) == v:
            kept.append((k, v, mine))
    if not kept:
        return None
    return (f"note: env={env_choice}'s preset is tuned for algo={tuned_for}, and this algo={algo_choice} run keeps its "
            + ", ".join(f"{k}={v} ({algo_choice}: {d})" for k, v, d in kept)
            + f"; override them for algo={algo_choice}'s own")


@functools.cache
def known_keys() -> frozenset[str]:
    """The top-level keys of configs/config.yaml (the only ones a run reads), and the env and algo groups."""
    from omegaconf import OmegaConf

    root = OmegaConf.load(Path(__file__).resolve().parents[1] / "configs" / "config.yaml")
    return frozenset(k for k in root if k not in ("defaults", "hydra")) | {"env", "algo", "hydra"}


def rounding_notes(cfg: dict, per_iteration: int) -> list[str]:
    """What the on-device loop rounds: it runs whole iterations of `per_iteration` = num_envs × unroll_length
    env steps, so total_env_steps rounds up, and eval_every / checkpoint_every to whole iterations (down, at
    least one), learning_starts up to whole iterations, warmup_steps up to whole vector steps of num_envs (where
    the config sets them). One line naming each key that is not a multiple and the value the run uses instead
    (none where all are multiples)."""
    changed = []
    total = int(cfg.get("total_env_steps", 0))
    if total % per_iteration:
        changed.append(f"total_env_steps {total:,} -> {math.ceil(total / per_iteration) * per_iteration:,}")
    for key, default in (("eval_every", 10_000), ("checkpoint_every", 50_000)):
        value = int(cfg.get(key, default))
        if value % per_iteration:
            changed.append(f"{key} {value:,} -> {max(value // per_iteration, 1) * per_iteration:,}")
    starts = int(cfg.get("learning_starts") or 0)  # the first iteration whose end reaches it updates
    if starts % per_iteration and starts <= total:
        changed.append(f"learning_starts {starts:,} -> {math.ceil(starts / per_iteration) * per_iteration:,}")
    warmup, num_envs = int(cfg.get("warmup_steps") or 0), int(cfg.get("num_envs") or 1)
    if warmup % num_envs:  # every vector step that starts below it acts at random
        changed.append(f"warmup_steps {warmup:,} -> {math.ceil(warmup / num_envs) * num_envs:,} (whole vector steps "
                       f"of num_envs={num_envs})")
    notes = [f"note: whole iterations of num_envs x unroll_length = {per_iteration:,} env steps: "
             + ", ".join(changed)] if changed else []
    per_step, unroll = float(cfg.get("updates_per_step", 1.0)), int(cfg.get("unroll_length", 1))
    asked = per_step * unroll
    if abs(asked - round(asked)) > 1e-9:  # the iteration's updates are a whole number (TrainConfig's rounding)
        kept = int(math.floor(asked + 0.5 + 1e-9))
        notes.append(f"note: updates_per_step {per_step:g} x unroll_length {unroll} = {asked:g} updates an "
                     f"iteration -> {kept} (updates per vector step {kept / unroll:g})")
    return notes


class _MetricsLog:
    """metrics.csv and TensorBoard rows, written in step order.

    `evaluate` may still be compiling in the background when the first evaluations come due (`tqc_jax.run`
    starts training as soon as the iteration is compiled). Such an evaluation waits in a queue with a copy
    of the agent it is for, and the rows from it on are written, evaluations included, once the program is
    ready: the files are the same as if training had waited for the compile, and only the writing is later.
    With a `BackgroundEvaluator` (eval_device=cpu) every evaluation is submitted at once and runs beside
    training; a row is written once its evaluation (and every earlier row's) has come back.
    More than `max_pending` waiting evaluations wait for the oldest ones; `wait=True` (a checkpoint's row, the
    last row) for all. An evaluation that fails costs only itself: its row is written without it, then the
    error is raised (after the later rows are written too, where `wait`).
    """

    def __init__(self, csv_path: Path, writer: Any, evaluate: Callable, max_pending: int = 8):
        self.csv_path, self.writer, self.evaluate, self.max_pending = csv_path, writer, evaluate, max_pending
        self.background = isinstance(evaluate, BackgroundEvaluator)
        self.pending: list[tuple[dict, Any]] = []  # (row, None | (agent, stats, key) to evaluate | Future)
        self.last_eval = float("nan")

    def add(self, row: dict, evaluation: tuple | None = None, wait: bool = False) -> None:
        """Log `row`; `evaluation` = the (agent, obs_stats, key) to evaluate into it."""
        if evaluation is not None and self.background:
            evaluation = self.evaluate.submit(*evaluation)  # copies what it needs before the next donation
        elif evaluation is not None and not (ready(self.evaluate) and not self.pending):
            # copied: the next iteration donates the state these arrays belong to
            evaluation = jax.tree.map(lambda x: x.copy() if isinstance(x, jax.Array) else x, evaluation)
        self.pending.append((row, evaluation))
        while sum(e is not None for _, e in self.pending) > self.max_pending:
            self._write_head(wait=True)  # the oldest only: the loop waits for as few evaluations as it can
        self.flush(wait=wait)

    def _done(self, evaluation: Any) -> bool:
        if isinstance(evaluation, Future):
            return evaluation.done()
        return evaluation is None or ready(self.evaluate)

    def flush(self, wait: bool = False, final: bool = False) -> None:
        """Write the queued rows whose evaluations are done (or can run at once), in order, up to the first
        still running or waiting for its program; all of them, waiting, with `wait`. `final` (a run on its way
        out) writes them all now: a background evaluation that is running is waited for (it ends before the
        process can anyway), one still queued is cancelled, and an in-line one still compiling is not waited
        for; those rows are written without their evaluation. A background evaluation that failed raises
        here after its row is written without it, so the rows after it are not lost; with `final` it is only
        reported, since the run is already ending on its own account."""
        if final and not wait:  # the queued ones first: one let go by a finished predecessor would start
            for _, evaluation in self.pending:
                if isinstance(evaluation, Future):
                    evaluation.cancel()  # False, and nothing changes, for one running or done
        failure = None
        while self.pending:
            try:
                if not self._write_head(wait, final):
                    break
            except Exception as err:  # noqa: BLE001 - its row is written; where waiting, the later rows too
                if not wait:
                    raise
                failure = failure or err
        if failure is not None:
            raise failure

    def _write_head(self, wait: bool = False, final: bool = False) -> bool:
        """Write the first queued row as `flush` would; False where it must wait and may not."""
        row, evaluation = self.pending[0]
        done = self._done(evaluation)
        if not (done or wait or final):
            return False
        failure = None
        if isinstance(evaluation, Future):
            if not evaluation.cancelled():  # done, or running (then waited for), or waited for with `wait`
                try:
                    row.update(check_evaluation(evaluation.result(), row["env_steps"]))
                    self.last_eval = row["eval_return_mean"]
                except Exception as e:  # noqa: BLE001 - re-raised below once the row is safe
                    failure = e
        elif evaluation is not None and (done or wait):
            try:
                row.update(check_evaluation(_scalars(self.evaluate(*evaluation)), row["env_steps"]))
                self.last_eval = row["eval_return_mean"]
            except Exception as e:  # noqa: BLE001 - re-raised below once the row is safe
                failure = e
        self.pending.pop(0)
        _append_csv(self.csv_path, row)
        if self.writer is not None:
            for k, v in row.items():
                if math.isfinite(v):  # episode_return is NaN in iterations where no episode ended
                    self.writer.add_scalar(k, v, row["env_steps"])
            self.writer.flush()
        if failure is not None:
            if not final:
                # in line: the error itself (out of memory, say), as the loop raises it; a NonFiniteError as itself
                # in the background too (its message names the env step), so it is caught by type either way
                if not self.background or isinstance(failure, NonFiniteError):
                    raise failure
                raise RuntimeError(f"the evaluation at env step {row['env_steps']:,} failed on "
                                   f"eval_device=cpu: {type(failure).__name__}: {failure}") from failure
            print(f"warning: the evaluation at env step {row['env_steps']:,} failed "
                  f"({type(failure).__name__}: {failure}); its row is written without it", file=sys.stderr)
        return True

    def _write_rest(self) -> None:
        """The queued rows, each without its evaluation (none is waited for again)."""
        for row, _ in self.pending:
            _append_csv(self.csv_path, row)
        self.pending = []

    def settle(self) -> None:
        """Before an interrupt's checkpoint: write every queued row, waiting for the background evaluations (at
        most `max_pending`); an in-line one still compiling is not waited for (written without it, as on the way
        out). A second signal during the wait writes the rest without their evaluations and is absorbed here, so
        the caller still saves its checkpoint; an evaluation that failed is reported, its row written without it."""
        try:
            self.flush(wait=self.background, final=not self.background)
        except KeyboardInterrupt:
            self._write_rest()
            _say("a second signal: the rows waiting for their evaluations are written without them")
        except Exception as err:  # noqa: BLE001 - the interrupt goes on; the failure is said
            self._write_rest()
            print(f"warning: an evaluation failed while the interrupted run wrote its rows ({type(err).__name__}: "
                  f"{err}); its row is written without it", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Write what is queued (see `flush(final=True)`) and close TensorBoard, also where a row cannot be written.
        A second signal while it waits for a running evaluation: the queued rows are written without their
        evaluations, then the signal goes on."""
        try:
            self.flush(final=True)
        except BaseException:
            self._write_rest()
            raise
        finally:
            if self.writer is not None:
                self.writer.close()
                self.writer = None


class _Progress:
    """A console progress bar: steps, steps/s, latest eval return, ETA. Redrawn in place on a terminal;
    elsewhere (logs, CI) one line at each logging point."""

    def __init__(self, total: int, start: int, width: int = 24):
        self.total, self.start, self.width = total, start, width
        self.t0 = self.last = time.time()
        self.tty = sys.stdout.isatty()

    def due(self) -> bool:
        if not self.tty or time.time() - self.last < 1.0:
            return False
        self.last = time.time()
        return True

    def show(self, step: int, last_eval: float, newline: bool = False) -> None:
        rate = (step - self.start) / max(time.time() - self.t0, 1e-9)
        eta = max(self.total - step, 0) / max(rate, 1e-9)  # the last iteration may pass the budget: 0, not -0
        filled = int(self.width * min(step / self.total, 1.0))
        bar = "#" * filled + "-" * (self.width - filled)
        shown = f"{last_eval:,.1f}" if math.isfinite(last_eval) else "-"  # none yet
        text = (f"[{bar}] {step:>10,d}/{self.total:,d}  {rate:,.0f} steps/s  eval return {shown}  "
                f"ETA {eta:,.0f} s")
        if self.tty:  # \x1b[K clears what a longer line before left to the right of this one
            print("\r" + text + "\x1b[K", end="\n" if newline else "", flush=True)
        elif newline:
            print(text, flush=True)


def plot_learning_curve(csv_path: Path, png_path: Path, cfg: dict) -> None:
    """`_plot_learning_curve`, called as a run ends however it ends (finished, interrupted, stopped on a NaN): a
    failure to plot is said and never replaces the run's own outcome."""
    try:
        _plot_learning_curve(csv_path, png_path, cfg)
    except Exception as err:  # noqa: BLE001 - the run's result (its rows, its checkpoint) stands without a plot
        print(f"no learning-curve PNG ({type(err).__name__}: {err})", flush=True)


def _plot_learning_curve(csv_path: Path, png_path: Path, cfg: dict) -> None:
    """Eval return (mean, min–max band) against env steps and wall-clock, from the whole CSV."""
    if not csv_path.exists():
        return
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        print("matplotlib is not installed: no learning-curve PNG", flush=True)
        return
    rows = [r for r in csv.DictReader(csv_path.open()) if r.get("eval_return_mean") not in (None, "", "nan")]
    if not rows:
        return
    steps = np.array([float(r["env_steps"]) for r in rows])
    wall = np.array([float(r["wall_s"]) for r in rows])
    mean, low, high = (np.array([float(r[k]) for r in rows]) for k in
                       ("eval_return_mean", "eval_return_min", "eval_return_max"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, x, label in ((axes[0], steps, "env steps"),
                         (axes[1], wall, "wall-clock s of training (a resume's goes on from where its run stopped)")):
        ax.plot(x, mean, marker="o")
        ax.fill_between(x, low, high, alpha=0.25)
        ax.xaxis.set_major_formatter(matplotlib.ticker.EngFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("eval return")
        ax.grid(alpha=0.3)
    seed, lanes = int(cfg.get("seed", 0)), int(cfg.get("num_seeds", 1))
    seeds = f"seed {seed}" if lanes == 1 else f"seeds {seed}..{seed + lanes - 1} (mean over the lanes)"
    fig.suptitle(f"{cfg['algo']['name']} on {cfg['env']['name']}, {seeds}")
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


class DeferredInterrupt:
    """While a training loop runs, SIGINT (Ctrl-C) and SIGTERM (a scheduler's preemption) only set
    `requested`; the loop reads it between steps, where the state is whole (an interrupt inside a
    call that donates the state would lose it), and stops with a checkpoint. A second signal
    interrupts at once. Outside the main thread signals cannot be caught, and nothing changes."""

    SIGNALS = ("SIGINT", "SIGTERM")

    def install(self) -> "DeferredInterrupt":
        import signal
        import threading

        self.requested, self._previous = False, {}
        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                number = getattr(signal, name)
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True  # only the flag: printing here could re-enter a stdout write under way

    def check(self) -> None:
        if self.requested:
            _say("\ninterrupt: stopping here with a checkpoint (a second signal stops at once)")
            raise KeyboardInterrupt

    def restore(self) -> None:
        """The handlers from before `install`: call it in the loop's `finally`."""
        import signal

        for number, handler in self._previous.items():
            signal.signal(number, handler)


def _say(message: str) -> None:
    """A print that a reader gone with the same Ctrl-C (a `| tee`) cannot turn into a failure."""
    try:
        print(message, flush=True)
    except OSError:
        pass


def _donated(state: Any) -> bool:
    """Whether a jitted call that donated `state` has taken its arrays (a second signal arrived inside it)."""
    return any(x.is_deleted() for x in jax.tree.leaves(state) if isinstance(x, jax.Array))


def save_on_interrupt(run_dir: Path, current: Callable[[], tuple[int, Any]], cfg: dict, normaliser: bool = True,
                      since_row: dict | None = None) -> None:
    """An interrupted loop: checkpoint the state reached, so a resume loses nothing. Best effort: a
    second, immediate interrupt can fall inside a call that donated the state; then the last
    periodic checkpoint is the one to resume from. A state whose networks or normaliser went non-finite
    since the last logging point is not saved: the last good checkpoint stays the latest. `since_row`: what
    the loop had counted since its last metrics row when the interrupt stopped it (its clock, `wall_s`, read
    before the rows were settled and the checkpoint written; on device the episodes ended), saved inside the
    checkpoint (`interrupt_point`) so that a resume from it writes the uninterrupted run's rows."""
    try:
        step, state = current()
        if _donated(state):
            found = checkpoint.latest(run_dir / "checkpoints")  # a second signal inside the step that took it
            _say(f"interrupted inside a step (a second signal): the state was handed to it, so nothing is saved; "
                 f"the last checkpoint is {found[1] if found else 'none'}; continue with resume={run_dir}")
            return
        path = run_dir / "checkpoints" / f"step_{int(step)}"
        if not checkpoint.is_complete(path):  # a whole one holds this very state (written just before, or resumed
            # from); an incomplete one (a partial copy) is replaced
            if not _learned_state_finite(state, normaliser):  # gone non-finite since the last logging point
                found = checkpoint.latest(run_dir / "checkpoints")
                _say(f"interrupted at env step {step}: the state reached holds a non-finite parameter or "
                     f"normaliser value (since the last logging point), so it is not checkpointed; the last "
                     f"checkpoint is {found[1] if found else 'none'}")
                return
            path = save_state(run_dir / "checkpoints", step, state, cfg)  # never delete it to rewrite it
        note = ""
        if since_row is not None:  # inside the whole checkpoint: it goes with it (pruned, replaced, copied)
            try:
                write_text_atomically(Path(path) / INTERRUPT_POINT, json.dumps({"env_steps": int(step), **since_row}))
            except Exception as err:  # noqa: BLE001 - the checkpoint itself is saved; a resume's first row then
                note = (f" (its counts since the last row were not saved: {type(err).__name__}: {err}; the "  # counts
                        f"resume's first row counts only what follows)")  # from the resume on
        _say(f"interrupted at env step {step}: checkpoint {path}{note}; continue with resume={run_dir}")
    except Exception as e:  # noqa: BLE001 - the interrupt itself is what the caller re-raises
        found = checkpoint.latest(run_dir / "checkpoints")
        _say(f"interrupted: the state could not be saved ({type(e).__name__}: {e}); "
             f"the last checkpoint is {found[1] if found else 'none'}")


INTERRUPT_POINT = "interrupted.json"


def interrupt_point(checkpoint_path: Path | None, step: int | None) -> dict:
    """What the run had counted since its last metrics row when it was interrupted at env step `step`, read from
    the interrupt's checkpoint at `checkpoint_path` (`save_on_interrupt`'s `since_row`: `wall_s`, the run's
    clock then; on device `episodes_finished` and `episode_return_sum`, the episodes ended since that row), so
    that a resume from it writes the rows the run would have written uninterrupted; {} for a fresh run (None),
    a periodic checkpoint (its row was written: nothing is pending) or an unreadable file. Kept inside the
    checkpoint, it belongs to that state alone: another history's checkpoint of the same step has none."""
    if checkpoint_path is None or step is None:
        return {}
    path = Path(checkpoint_path) / INTERRUPT_POINT
    if not path.exists():
        return {}
    try:
        point = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(point, dict) or point.get("env_steps") != int(step) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in point.values()):
        return {}
    return point


def nonfinite_learned_lanes(state: Any, lanes: int = 1, normaliser: bool = True) -> list[int]:
    """The lanes (0 .. lanes − 1; [0] without lanes) whose agent (networks, targets, temperature, optimiser
    moments) or, with `normaliser` (a run that normalises), observation normaliser holds a non-finite value,
    checked on the state's device (one small array comes back); the buffer is left out. log α = −inf is a
    fixed temperature of 0 (`autotune_alpha=false init_alpha=0`, no entropy bonus), not a fault."""
    agent = state.agent
    if hasattr(agent, "log_alpha"):
        agent = agent._replace(log_alpha=jnp.where(jnp.isneginf(agent.log_alpha), 0.0, agent.log_alpha))
    leaves = [x for x in jax.tree.leaves((agent, state.obs_stats) if normaliser else agent)
              if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.inexact)]
    if not leaves:
        return []
    per_leaf = [jnp.isfinite(x).reshape((lanes, -1) if lanes > 1 else (1, -1)).all(axis=1) for x in leaves]
    finite = np.asarray(jnp.stack(per_leaf).all(axis=0))
    return [int(i) for i in np.flatnonzero(~finite)]


def check_learned_state(step: int, state: Any, seeds: list[int] | None = None, normaliser: bool = True) -> None:
    """Stop (NonFiniteError) where the state's agent or normaliser went non-finite: at every logging point,
    before its checkpoint. A row's losses are from before each update's step, so a NaN gradient in a row's
    last update, or a normaliser overflowed by a huge but finite observation, shows in no row; saved, it
    would be resumed from, and keep_checkpoints would prune the good checkpoints behind it. `seeds`: a host
    run's lanes, named in the message; `normaliser`: whether the run normalises (else the unread normaliser is
    not checked)."""
    bad = nonfinite_learned_lanes(state, len(seeds) if seeds else 1, normaliser)
    if bad:
        raise NonFiniteError(f"non-finite parameter or normaliser value at env step {step} (the networks, their "
                             f"optimiser state" + (" or the observation normaliser)" if normaliser else ")")
                             + (f" in the lanes of seeds {[seeds[i] for i in bad]}" if seeds and len(seeds) > 1 else "")
                             + "; the run stopped and the last checkpoint, from before it, is kept")


def _learned_state_finite(state: Any, normaliser: bool = True) -> bool:
    """Whether the agent and (with `normaliser`) the observation normaliser of a training state hold only finite
    values (`nonfinite_learned_lanes`, over all lanes at once)."""
    return not nonfinite_learned_lanes(state, 1, normaliser)


def save_after_failure(run_dir: Path, step: int, state: Any, cfg: dict) -> None:
    """The checkpoint due at a logging point whose evaluation or row failed: the state is whole and was checked
    finite, so it is saved; a save that fails too is reported, and the first error is the one raised."""
    try:
        path = save_state(run_dir / "checkpoints", step, state, cfg)
        _say(f"the row at env step {step} failed; its checkpoint was written: {path}")
    except Exception as err:  # noqa: BLE001 - the caller raises the failure that came first
        found = checkpoint.latest(run_dir / "checkpoints")
        _say(f"the row at env step {step} failed, and so did its checkpoint ({type(err).__name__}: {err}); the last "
             f"checkpoint is {found[1] if found else 'none'}")


def save_state(directory: Path, step: int, state: Any, cfg: dict) -> Path:
    """A checkpoint of the whole training state; without the replay buffer if checkpoint_buffer=false. In a run
    directory (one with policy.json) the policy of it is saved too (`save_policy`); with keep_checkpoints=K only
    the newest K checkpoints stay."""
    path = checkpoint.save(directory, step, state if cfg.get("checkpoint_buffer", True) else state._replace(buffer=None))
    if (directory.parent / POLICY_INFO).exists():
        save_policy(directory.parent, step, state)
    if cfg.get("keep_checkpoints"):  # once the new one is complete: the older ones past the newest K go
        checkpoint.prune(directory, cfg["keep_checkpoints"])
    return path


POLICY_INFO = "policy.json"


def _write_policy_info(run_dir: Path, cfg: dict, train_cfg, obs_size: int, action_size: int) -> None:
    """What the saved policy needs besides its arrays: the sizes, the lanes, whether observations are normalised
    (read from the loop's built config, `train_cfg`: a caller's dict may leave a key to the loop's default)."""
    info = dict(obs_size=int(obs_size), action_size=int(action_size), num_seeds=int(getattr(train_cfg, "num_seeds", 1)),
                normalize_obs=bool(train_cfg.normalize_obs), env=cfg["env"]["name"], algo=cfg["algo"]["name"])
    write_text_atomically(run_dir / POLICY_INFO, json.dumps(info, indent=2))


def save_policy(run_dir: Path, step: int, state: Any) -> Path:
    """RUN/policy/step_N: the actor's parameters and the observation normaliser of `state` (every lane's), the
    run's final policy once the run ends: what `load_policy` reads without building an env or reading a
    checkpoint's buffer. The older one goes once the new one is complete."""
    path = checkpoint.save(run_dir / "policy", step, (state.agent.actor_params, state.obs_stats))
    for other_step, other in checkpoint.steps(run_dir / "policy"):  # every other one, a newer one too: a run
        if other_step != int(step):  # resumed from an older checkpoint left the abandoned newest behind
            shutil.rmtree(other, ignore_errors=True)
    return path


def _saved_policy(run_dir: Path, lane: Any) -> tuple[Callable, int] | None:
    """(`load_policy`'s function, the observation size) from RUN/policy (no env built), or None where the run has
    none of its newest checkpoint's step (a run from before the policy files, a copy without them, one resumed
    from an older checkpoint that has not saved since)."""
    found = checkpoint.latest(run_dir / "policy")
    newest = checkpoint.latest(run_dir / "checkpoints")
    if not (run_dir / POLICY_INFO).exists() or found is None or (newest is not None and newest[0] != found[0]):
        return None
    from omegaconf import OmegaConf

    info = json.loads((run_dir / POLICY_INFO).read_text())
    cfg = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
    n = info["num_seeds"]
    lanes = SimpleNamespace(num_seeds=n, seed=int(cfg.get("seed", 0)))  # what `host_loop.check_lane` reads
    _check_lane(lane, lanes if gym_envs.is_gym(cfg["env"]["name"]) else None)
    algo_cfg, make_agent = algorithm(cfg)
    agent = make_agent(algo_cfg, info["obs_size"], info["action_size"])
    template = (agent.init(jax.random.key(0)).actor_params, RunningStats.create(info["obs_size"]))
    if n > 1:
        template = jax.tree.map(lambda x: jnp.stack([x] * n), template)
    actor_params, stats = checkpoint.restore(found[1], template)
    if n > 1:
        actor_params, stats = jax.tree.map(lambda x: x[int(lane)], (actor_params, stats))
    # whether the run normalised: its config, else its loop's default (policy.json files written before session 29
    # could say false for a dict run that left it to the on-device default, true)
    default = HostConfig.normalize_obs if gym_envs.is_gym(cfg["env"]["name"]) else TrainConfig.normalize_obs
    normalize = stats.normalize if cfg.get("normalize_obs", default) else (lambda x: x)
    return (lambda obs: agent.act(actor_params, normalize(obs), deterministic=True)), int(info["obs_size"])


def holds_buffer(path: Path, template: Any) -> bool:
    """Whether the checkpoint at `path` holds the replay buffer: its arrays are those of a whole state shaped as
    `template` (concrete or abstract), not of the state less its buffer. Read from the checkpoint, not from
    `checkpoint_buffer`, which a resume may change: it says how the checkpoints the run writes are saved."""
    return checkpoint.stored_shapes(path) == checkpoint.saved_shapes(template)


def restore_state(path: Path, template: Any) -> Any:
    """The inverse of `save_state`; a checkpoint saved without its buffer restores with the template's empty one."""
    if holds_buffer(path, template):
        return checkpoint.restore(path, template)
    return checkpoint.restore(path, template._replace(buffer=None))._replace(buffer=template.buffer)


def resume_refill_steps(cfg: dict, env_steps: int, buffer_held: bool, capacity: int) -> int:
    """The env steps a run collects before its updates resume, where it continues a checkpoint saved without
    its replay buffer (`checkpoint_buffer=false`; `buffer_held` false, read from the checkpoint, `holds_buffer`):
    `resume_refill_steps`, or where that is null (the default) as many as the buffer held at the checkpoint,
    `env_steps` (one transition a step), at most `capacity`; 0 for a run that starts afresh or has its buffer
    (even an empty one: an n-step run's checkpoint inside its window's filling steps). On BipedalWalker (CPU, session 19, 2 seeds, 8,000 env steps
    of learning after the resume) a 2,000-step refill (the loop's own pre-learning fill, the default before)
    gave no episode >= 250 in 46, against 9 in 27 for the runs uninterrupted with their buffers; refilling as
    many steps as the buffer held gave 7 in 33. Refilling costs env steps only, no updates (20,000 steps took
    65 s of a 2-core CPU, against 20 min to collect them while learning). Only the buffer itself continues a
    run as it was (BENCHMARKS.md, README)."""
    value = cfg.get("resume_refill_steps")
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
        raise ValueError(f"resume_refill_steps={value!r} is invalid: must be null (as many env steps as the buffer "
                         f"held, at most buffer_capacity) or an integer >= 0 (env steps)")
    if env_steps == 0 or buffer_held:
        return 0
    return min(env_steps if value is None else value, capacity)


def _write_config(path: Path, cfg: dict) -> None:
    from omegaconf import OmegaConf

    path.write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))


def _changed_settings(before: Any, after: Any, prefix: str = "") -> list[str]:
    """`key: old -> new` for each setting (dotted key) whose value differs between two config dicts."""
    if not (isinstance(before, dict) and isinstance(after, dict)):
        return [] if before == after else [f"{prefix}: {_plain(before)!r} -> {_plain(after)!r}"]
    return [line for key in sorted(set(before) | set(after), key=str)
            for line in _changed_settings(before.get(key), after.get(key), f"{prefix}{key}" if not prefix
                                          else f"{prefix}.{key}")]


def _record_resume_config(run_dir: Path, cfg: dict, at: int, saved: dict | None) -> None:
    """A resume that changes settings (a larger total_env_steps, say) writes them into the run's config.yaml
    (`saved` as read before, None where there was none), so the next `resume=RUN_DIR`, `evaluate` and
    `load_policy` read what the run now is; the config before is kept as config_before_step_<at>.yaml (the
    first one kept where a resume at that step ran before)."""
    from omegaconf import OmegaConf

    path = run_dir / "config.yaml"
    now = OmegaConf.to_container(OmegaConf.create({**cfg, "resume": (saved or {}).get("resume")}), resolve=True)
    changed = _changed_settings(saved, now) if saved is not None else ["(no config.yaml before)"]
    if not changed:
        return
    kept = run_dir / f"config_before_step_{at}.yaml"
    if saved is not None and not kept.exists():
        path.replace(kept)
    _write_config(path, now)
    print(f"resume: config.yaml now holds this resume's settings ({'; '.join(changed)})"
          + (f"; the run's config before is {kept.name}" if saved is not None else ""), flush=True)


def write_text_atomically(path: Path, text: str) -> None:
    """`path` holds `text` whole or its old content, never half of either (a crash or a kill mid-write)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_csv_atomically(path: Path, fields: list[str], rows: list[dict]) -> None:
    """`path` as a CSV of `rows` under `fields`, written whole or not at all (`write_text_atomically`'s way)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _append_csv(path: Path, row: dict) -> None:
    """Append `row` under the file's header. A row with columns the header lacks (the first eval after
    checkpoint-only rows, a run resumed by a newer version) rewrites the file with the wider header,
    so every line keeps the same columns; absent values are empty."""
    fields: list[str] = []
    if path.exists():
        with path.open(newline="") as f:
            fields = next(csv.reader(f), [])
    missing = [k for k in row if k not in fields]
    if missing and fields:
        with path.open(newline="") as f:
            old_rows = list(csv.DictReader(f))
        fields = fields + missing
        write_csv_atomically(path, fields, old_rows)  # a crash mid-rewrite leaves the old file whole
    elif missing:
        fields = list(row)
        with path.open("w", newline="") as f:
            csv.DictWriter(f, fieldnames=fields).writeheader()
    with path.open("a", newline="") as f:
        csv.DictWriter(f, fieldnames=fields).writerow(row)


def _tensorboard(path: Path, resumed_at: int | None = None):
    """TensorBoard's writer for `path`; a resume at env step `resumed_at` hides the events written after
    that step by the run it continues (TensorBoard's purge step), as `drop_rows_after` does for the CSVs."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path), purge_step=None if resumed_at is None else int(resumed_at) + 1)


def last_wall_s(path: Path) -> float:
    """The `wall_s` of a metrics CSV's last row (0 without one): where a resumed run's clock goes on from (unless
    it resumes from an interrupt's checkpoint, which holds the clock of the interrupt: `interrupt_point`), so
    the column (and the learning curve's wall-clock panel) never runs backwards; the time the run was stopped
    for does not count."""
    if not path.exists():
        return 0.0
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    try:
        return float(rows[-1]["wall_s"]) if rows else 0.0
    except (KeyError, TypeError, ValueError):  # an older file's rows without the column
        return 0.0


def drop_rows_after(path: Path, keep: Callable[[dict], bool]) -> int:
    """A resumed run's CSV without the rows the run it continues wrote after its checkpoint (a run killed
    hard, or stopped by a fault, writes rows past its last checkpoint; resuming would repeat them).
    Rewrites `path` keeping the rows `keep` accepts, through a temporary file (a crash mid-rewrite leaves
    the old file whole); returns the number dropped."""
    if not path.exists():
        return 0
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields, rows = reader.fieldnames or [], list(reader)
    kept = [r for r in rows if keep(r)]
    if len(kept) < len(rows):
        write_csv_atomically(path, fields, kept)
    return len(rows) - len(kept)


def _steps_at_most(step: int) -> Callable[[dict], bool]:
    return lambda row: int(float(row["env_steps"])) <= step


def initial_key(train_cfg: Any) -> jax.Array:
    """The key a trainer's `init` takes: key(seed); a host loop with lanes takes one per lane."""
    if isinstance(train_cfg, HostConfig):
        return host_loop.initial_key(train_cfg)
    return jax.random.key(train_cfg.seed)


class LoadedAgent(NamedTuple):
    """What evaluation and inference need of a checkpoint: the agent (actor, critics, α, optimisers) and the
    observation normaliser; the rest (the replay buffer above all) stays on disk."""

    agent: Any
    obs_stats: Any


def _check_lane(lane: Any, host: Any | None) -> None:
    """A valid lane of a run: `host` its HostConfig (or what has its num_seeds and seed), None on device."""
    if host is not None:
        host_loop.check_lane(lane, host)
    elif lane != 0:
        raise ValueError(f"lane={lane!r} is invalid: only host-loop runs with num_seeds > 1 have lanes")


def load_state(run_dir: Path, trainer: Any, train_cfg: Any, lane: int = 0,
               step: int | None = None) -> tuple[int, LoadedAgent]:
    """(step, agent and normaliser) of a run's newest checkpoint, or of `checkpoints/step_{step}` where `step`
    is given (an error lists the run's steps where it has none); of a host run with lanes, lane `lane`'s (the run of seed
    `seed + lane`), shaped as a one-seed run's. Read with `checkpoint.restore_part` against the state's shapes
    alone: the replay buffer (gigabytes for a 1M-transition humanoid) is neither read nor allocated."""
    found = checkpoint.latest(run_dir / "checkpoints") if step is None else \
        (step, run_dir / "checkpoints" / f"step_{step}")
    if found is None:
        raise ValueError(f"run_dir={str(run_dir)!r} has no checkpoint in {run_dir / 'checkpoints'}")
    if not checkpoint.is_complete(found[1]):
        have = [at for at, _ in checkpoint.steps(run_dir / "checkpoints")]
        raise ValueError(f"step={step!r} is invalid: {run_dir / 'checkpoints'} has no complete checkpoint of that step; "
                         f"it has steps {have or 'none'}")
    _check_lane(lane, train_cfg if isinstance(train_cfg, HostConfig) else None)  # before the restore
    template = jax.eval_shape(trainer.init, initial_key(train_cfg))
    if not holds_buffer(found[1], template):
        template = template._replace(buffer=None)  # as `save_state` wrote it
    loaded = LoadedAgent(*checkpoint.restore_part(found[1], template, lambda s: (s.agent, s.obs_stats)))
    if isinstance(train_cfg, HostConfig):
        loaded = LoadedAgent(*host_loop.lane(tuple(loaded), lane, train_cfg))
    return found[0], loaded


def close_envs(trainer: Any, env: Any = None) -> None:
    """Close a host trainer's gymnasium eval env and, where given, its training env (their simulators,
    processes where async); on-device trainers and envs hold none."""
    for e in (getattr(trainer, "eval_env", None), env if getattr(env, "is_host", False) else None):
        if e is not None:
            e.close()


def load_run(run_dir: Path, eval_envs: int, lane: int = 0, step: int | None = None,
             episode_length: int | None = None) -> tuple[dict, Any, int, LoadedAgent]:
    """(config, trainer with `eval_envs` eval envs, step, agent and normaliser) of a run's newest checkpoint
    (or of `step`'s, as `load_state`), for `load_policy` and `evaluate`: no training env of a gymnasium run is
    made (`build(train_env=False)`); the caller closes the eval env (`close_envs`), which is closed here where
    the load fails. `episode_length`: the eval envs' time limit instead of the run's (the config returned says
    which was used)."""
    from omegaconf import OmegaConf

    if not (Path(run_dir) / "config.yaml").exists():
        raise ValueError(f"run_dir={str(run_dir)!r} is not a run directory: it has no config.yaml")
    cfg = OmegaConf.to_container(OmegaConf.load(Path(run_dir) / "config.yaml"), resolve=True)
    cfg["eval_envs"] = eval_envs
    if episode_length is not None:
        cfg["env"]["episode_length"] = episode_length
    if cfg.get("env", {}).get("vectorization") == "async" and (eval_envs == 1 or eval_envs > usable_cpus()):
        cfg["env"]["vectorization"] = "sync"  # a process per episode, or one just for the sizes: in this one (the
        # episodes are the same; a sync vector env steps its copies one after another)
    # evaluated in line, on the default device: nothing trains beside it, and the episodes are the same either way
    # (an evaluation's episodes do not depend on its shards, `train.make_trainer`'s evaluate_actor)
    for key, default in (("eval_device", None), ("eval_shards", "auto")):
        if key in cfg:
            cfg[key] = default
    trainer, train_cfg, _ = build(cfg, train_env=False)
    try:
        step, loaded = load_state(run_dir, trainer, train_cfg, lane, step)
    except BaseException:
        close_envs(trainer)
        raise
    return cfg, trainer, step, loaded


def load_policy(run_dir: str | Path, lane: int = 0, step: int | None = None):
    """A jitted `obs -> action` (deterministic, in [-1, 1]): the run's final policy (RUN/policy, the newest
    checkpoint's, read without an env), or that of `checkpoints/step_{step}`; of a host run with lanes
    (num_seeds > 1), the policy of lane `lane` (seed `seed + lane`). It takes one observation (obs_size,) or a
    batch (..., obs_size); another last axis is refused with the sizes. From a checkpoint, the replay buffer in it
    is neither read nor allocated (`load_state`)."""
    saved = _saved_policy(Path(run_dir), lane) if step is None else None  # the run's policy files: no env built
    if saved is None:  # from a checkpoint; a gymnasium run's one eval env gives the sizes, then closes
        _, trainer, _, loaded = load_run(Path(run_dir), 1, lane, step)
        close_envs(trainer)
        stats = loaded.obs_stats
        saved = functools.partial(trainer.policy, loaded.agent.actor_params, stats), int(stats.mean.shape[-1])
    act, size = saved

    def policy(obs):
        obs = jnp.asarray(obs)
        if obs.ndim == 0 or obs.shape[-1] != size:  # at trace time: the shapes are static
            raise ValueError(f"obs has shape {tuple(obs.shape)}: this run's policy takes ({size},) or (..., {size}) "
                             f"observations (run_dir={str(run_dir)!r})")
        return act(obs)

    return jax.jit(policy)


def _is_sweep(argv: list[str]) -> bool:
    return any(a in ("-m", "--multirun") for a in argv)


def _swept_keys(argv: list[str]) -> list[str]:
    """The keys a `-m` sweep gives several values (`key=a,b`, `key=range(...)`, `key=choice(...)`), seed aside (a
    run directory names its seed already); none without -m."""
    if not _is_sweep(argv):
        return []
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser, keys = OverridesParser.create(), []
    for a in argv:
        if a.startswith("-") or "=" not in a:
            continue
        try:  # Hydra's own grammar: `[64,64],[128,128]` sweeps two lists, `[1,2]` is one list
            (override,) = parser.parse_overrides([a])
        except Exception:  # noqa: BLE001 - Hydra itself reports a malformed override when it runs
            continue
        if override.is_sweep_override() and override.key_or_group not in ("seed", "run_dir"):
            keys.append(override.key_or_group + (f"@{override.package}" if override.package else ""))
    return keys


def _swept_settings(task_overrides: list[str], swept: list[str]) -> str | None:
    """This job's values of the swept keys, `key=value` joined by `_`, for its run directory's name."""
    values = dict(o.lstrip("+~").split("=", 1) for o in task_overrides if "=" in o)
    return "_".join(f"{k}={values[k]}" for k in swept if k in values) or None


def _refuse_one_run_dir_for_a_sweep(argv: list[str]) -> None:
    """`-m` with one plain `run_dir=X` for all its jobs: the second job would find the first's run there and stop
    after the first had trained. Refused before any job runs; a per-job directory is what works."""
    if not _is_sweep(argv):
        return
    for a in argv:
        if a.startswith("run_dir="):
            value = a.split("=", 1)[1]
            if not any(c in value for c in (",", "(", "${")):  # not swept, not per job
                raise SystemExit(f"run_dir={value!r} is one directory for every job of this sweep (-m): the second "
                                 f"job would find the first's run there. Give each job its own, e.g. "
                                 f"'run_dir={value}/${{hydra:job.num}}', or leave run_dir out (runs/<env>_<algo>_"
                                 f"s<seed>_<date-time>)")


SWEEP_CHECK_LIMIT = 256  # a sweep of more points is checked job by job only, as Hydra runs it (~0.1 s a point here)
# flags that choose other configs, or print instead of running: the sweep is left to Hydra as it is
_SWEEP_UNCHECKED_FLAGS = ("-cp", "--config-path", "-cn", "--config-name", "-cd", "--config-dir", "--experimental-rerun",
                          "-c", "--cfg", "-h", "--help", "--hydra-help", "-i", "--info", "-p", "--package",
                          "--shell-completion", "-sc")


def sweep_points(argv: list[str]) -> list[list[str]] | None:
    """Every job's overrides of a `-m` sweep, as Hydra's basic sweeper runs them (its own `split_arguments`:
    the product of the swept values, a later override of a key replacing an earlier one, `hydra.*` keys
    kept); None where they are left to Hydra (no sweep, a flag that picks another config or prints, a
    `hydra.searchpath` or launcher/sweeper choice, more than SWEEP_CHECK_LIMIT points)."""
    if not _is_sweep(argv) or any(a.split("=", 1)[0] in _SWEEP_UNCHECKED_FLAGS for a in argv):
        return None
    from hydra.core.override_parser.overrides_parser import OverridesParser

    args = [a for a in argv if not a.startswith("-")]
    if any(a.lstrip("+~").startswith(("hydra.searchpath", "hydra/")) for a in args):
        return None
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

        overrides = OverridesParser.create().parse_overrides(args)
        if math.prod(len(list(o.sweep_string_iterator())) if o.is_sweep_override() else 1 for o in overrides) \
                > SWEEP_CHECK_LIMIT:
            return None
        return [list(job) for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]
    except Exception:  # noqa: BLE001 - a malformed sweep, a glob over a config group: Hydra reports it itself
        return None


def check_sweep(argv: list[str]) -> None:
    """Check every point of a `-m` sweep as `run` checks its config before it builds anything (the run-level
    keys, the algo config, the loop's config) and refuse the sweep, naming the bad points and their errors,
    before the first job trains: on a GPU a bad point was found only once the points before it had trained.
    A point Hydra cannot compose here is left to its job (Hydra's own error, as before)."""
    points = sweep_points(argv)
    if not points or any(a.split("=", 1)[0].lstrip("+") == "resume" for a in argv):
        return
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf, open_dict

    if len(points) > 32:
        print(f"checking the sweep's {len(points)} points before its first job", flush=True)
    bad = []
    try:
        with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "configs"), version_base=None):
            for i, point in enumerate(points):
                try:
                    composed = compose("config", overrides=point, return_hydra_config=True)
                    with open_dict(composed):  # what `${hydra:job.num}` (a per-job run_dir, say) reads
                        composed.hydra.job.num, composed.hydra.job.id = i, str(i)
                    HydraConfig.instance().set_config(composed)
                    cfg = OmegaConf.to_container(composed, resolve=True)
                except Exception:  # noqa: BLE001 - composing is Hydra's to report, in the job
                    continue
                cfg.pop("hydra", None)
                try:
                    check_run_settings(cfg, notes=False)
                    loop_configs(cfg)
                except Exception as err:  # noqa: BLE001 - each point's own error, named below
                    own = isinstance(err, ValueError) and _raised_by_a_check(err)  # worded as a run's `Error:`
                    bad.append(f"  job {i} ({' '.join(point)}): {'' if own else type(err).__name__ + ': '}{err}")
    finally:
        HydraConfig.instance().cfg = None  # Hydra's own run sets it again; in-process callers get it as it was
    if bad:
        shown = bad[:20] + ([f"  ... and {len(bad) - 20} more"] if len(bad) > 20 else [])
        raise SystemExit(f"the sweep has {len(bad)} invalid point(s) of {len(points)}; no job was run:\n"
                         + "\n".join(shown))


def _resume_override(arg: str) -> str:
    """A resume's `key=value` as Hydra's `++key=value`: Hydra checks overrides against the default config it
    composes first (env=pendulum), where a key of the run's own env (`env.vectorization` of a gymnasium run, say)
    does not exist; `resume_config` merges them onto the run's saved config instead. Flags, Hydra's own keys,
    `+`/`~` forms and the env/algo groups (which `resume_config` refuses by name) pass unchanged."""
    key = arg.split("=", 1)[0]
    if "=" not in arg or arg.startswith(("-", "+", "~")) or key in ("resume", "env", "algo") or key.startswith("hydra"):
        return arg
    return "++" + arg


SWEEP_RECORD = "runs.csv"  # in a -m sweep's directory, beside Hydra's multirun.yaml: one row per job, at its end


def _record_sweep_job(hydra_cfg: Any, status: str, started: list, error: str) -> None:
    """Append a sweep job's row to `<sweep dir>/runs.csv`: job number, status (finished, refused, failed,
    interrupted), its run directory (absolute; empty where it was refused before one was known), its overrides,
    the error's first line."""
    path = Path(hydra_cfg.sweep.dir) / SWEEP_RECORD
    path.parent.mkdir(parents=True, exist_ok=True)
    row = [hydra_cfg.job.num, status, str(Path(started[0]).resolve()) if started else "",
           " ".join(hydra_cfg.overrides.task), error.splitlines()[0][:500] if error else ""]
    try:
        try:  # the header once: the job that creates the file writes it (parallel launchers' jobs too)
            with path.open("x", newline="") as f:
                csv.writer(f).writerow(["job", "status", "run_dir", "overrides", "error"])
        except FileExistsError:
            pass
        with path.open("a", newline="") as f:  # one short write per row
            csv.writer(f).writerow(row)
    except OSError as err:  # the record is a convenience: its failure never replaces the job's own result
        print(f"warning: could not record sweep job {hydra_cfg.job.num} in {path}: {err}", file=sys.stderr, flush=True)


def main() -> None:
    import hydra

    @hydra.main(config_path=str(Path(__file__).resolve().parents[1] / "configs"), config_name="config",
                version_base=None)
    def _main(cfg) -> None:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hydra_cfg = HydraConfig.get()
        sweep = hydra_cfg.mode == RunMode.MULTIRUN
        record = (lambda *row: _record_sweep_job(hydra_cfg, *row)) if sweep else None
        started = []  # the run directory, once known
        try:
            if cfg.get("resume"):
                with _refusals():
                    cfg = resume_config(cfg.resume, hydra_cfg.overrides.task)
            elif note := preset_note(hydra_cfg.runtime.choices, _as_dict(cfg)):
                print(note, flush=True)
            run(cfg, _swept_settings(hydra_cfg.overrides.task, swept), on_run_dir=started.append)
            if record:
                record("finished", started, "")
        except BaseException as err:
            if record:  # the sweep's record says what became of each job, and where it wrote
                record("interrupted" if isinstance(err, KeyboardInterrupt) else
                       "refused" if isinstance(err, ConfigError) else "failed", started,
                       f"{type(err).__name__}: {err}")
            if not isinstance(err, ConfigError):
                raise
            # one run: the message alone, exit status 1. In a sweep Hydra reports each failed job and the other
            # points still run (a SystemExit would end the sweep); HYDRA_FULL_ERROR=1 keeps the traceback
            if sweep or os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            print(f"Error: {err}\n(HYDRA_FULL_ERROR=1 shows the traceback)", file=sys.stderr, flush=True)
            raise SystemExit(1) from None

    if any(a.startswith("resume=") for a in sys.argv[1:]):
        sys.argv[1:] = [_resume_override(a) for a in sys.argv[1:]]
    _refuse_one_run_dir_for_a_sweep(sys.argv[1:])
    check_sweep(sys.argv[1:])
    swept = _swept_keys(sys.argv[1:])
    try:
        _main()
    except KeyboardInterrupt:  # the loop has checkpointed and said where; no traceback for a Ctrl-C
        raise SystemExit(130)


# settings that shape the checkpointed state (on device the env states; the host loop's lanes; the networks): fixed
# for a run's life. buffer_capacity is too where the checkpoint holds the buffer, which the checkpoint itself
# says (`_check_checkpoint_fits`)
_STATE_SHAPE_KEYS = ("num_envs", "num_seeds", "algo.n_critics", "algo.n_quantiles",
                     "algo.critic_hidden", "algo.actor_hidden", "algo.critic_layer_norm", "algo.d2rl")

# fixed keys added after runs existed: a saved config.yaml without one ran with this value (the field's default), so
# a resume compares against it rather than against the missing key's None
_ADDED_LATER = {"algo.d2rl": False, "env.action_repeat": 1}


# what else a resume cannot change, and why: the checkpoint's state holds it (where the state's value would silently
# win over the override), or the buffer and the networks were filled and trained under it
_RESUME_FIXED = {
    "normalize_obs": "the checkpoint's networks were trained on the observations as the run fed them",
    "n_step": "the checkpoint's state holds the run's n-step windows",  # on device only: each host row has its own γ^k
    "reward_scale": "the replay buffer holds rewards at the run's scale and the critics learnt values at it",
    "seed": "the checkpoint's state carries the run's random keys, so the run would go on as the old seed's",
    "unroll_length": "the run's steps are whole iterations of num_envs x unroll_length, its budget, rows and "
                     "checkpoints counted in them",
    "lane_hparams": "the checkpoint's state holds each lane's settings",
    "algo.name": "the checkpoint holds that algorithm's state",
    "algo.init_alpha": "the checkpoint's state holds α as the run left it",
    **{f"algo.{k}": "the checkpoint's state holds it (a traced setting of the agent), whose value would win"
       for k in HParams._fields},
}
# env.* keys a resume may change: the time limit, and how a gymnasium run's envs are vectorised
_RESUMABLE_ENV_KEYS = ("episode_length", "vectorization")


def _plain(value: Any) -> Any:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(value) if OmegaConf.is_config(value) else value


def check_resume_settings(saved: Any, cfg: Any) -> None:
    """Refuse, by name, a resume config `cfg` that changes what the run's `saved` config fixes for its life
    (`_STATE_SHAPE_KEYS`, `_RESUME_FIXED`, the env's task keys); both are configs or dicts."""
    from omegaconf import OmegaConf

    saved, cfg = (OmegaConf.create(c) if isinstance(c, dict) else c for c in (saved, cfg))
    host = gym_envs.is_gym(OmegaConf.select(saved, "env.name"))
    fixed = {key: "the checkpoint's state has the run's shapes" for key in _STATE_SHAPE_KEYS}
    fixed |= {key: why for key, why in _RESUME_FIXED.items() if not (host and key in ("n_step", "unroll_length"))}
    task = "the env's settings define the task the checkpoint's networks (and its buffer) learnt"
    saved_env = OmegaConf.select(saved, "env", default=None) or {}
    env_keys = set(saved_env) | set(OmegaConf.select(cfg, "env", default=None) or {})
    fixed |= {f"env.{k}": task for k in sorted(map(str, env_keys)) if k not in _RESUMABLE_ENV_KEYS}
    for key, why in fixed.items():
        if key == "num_envs" and host:
            continue  # a host run's checkpoint holds no env states
        before, after = (OmegaConf.select(c, key, default=_ADDED_LATER.get(key)) for c in (saved, cfg))
        if before == after:
            continue
        if key.startswith("env.") and key[4:] not in saved_env and key not in _ADDED_LATER:  # a mistyped key, or
            # one of another env (a key added later had its default there, which the message below names)
            raise ValueError(f"{key}={_plain(after)!r}: the run's env has no setting {key[4:]!r} (its settings: "
                             f"{', '.join(sorted(map(str, saved_env)))}), and a resume cannot add one")
        raise ValueError(f"{key}={_plain(after)!r} differs from the run's {key}={_plain(before)!r}: {why}, "
                         f"so a resume cannot change {key}")


def resume_config(run_dir: str | Path, overrides: list[str]) -> dict:
    """The run's own saved config, with the command line's `key=value` overrides on top (e.g. a larger
    total_env_steps); choosing another env or algo group is refused, since the state would not fit."""
    from omegaconf import OmegaConf

    path = Path(run_dir) / "config.yaml"
    if not path.exists():
        raise ValueError(f"resume={str(run_dir)!r}: no config.yaml there; is it a run directory?")
    rest = [o for o in overrides if not o.startswith("resume=")]
    groups = [o for o in rest if o.split("=", 1)[0].lstrip("+~") in ("env", "algo")]
    if groups:
        raise ValueError(f"resume={str(run_dir)!r} continues that run's own env and algo; drop {groups}")
    saved = OmegaConf.load(path)
    cfg = OmegaConf.merge(saved, OmegaConf.from_dotlist([o.lstrip("+") for o in rest]))
    check_resume_settings(saved, cfg)
    cfg.resume = str(run_dir)
    return OmegaConf.to_container(cfg, resolve=True)


if __name__ == "__main__":
    sys.exit(main())
