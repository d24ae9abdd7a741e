"""The on-device trainer against Brax's own SAC and PPO: return vs wall-clock, steps/s, compile time.

What it runs (each run in its own child process, so a crash costs only that run and every run
starts from a cold process: wall-clock counts from the child's start of work, compilation included)
  brax   `brax.training.agents.sac` on ant and hopper and `...ppo` on ant and humanoid with the tuned
         settings of Brax's training notebook (see BRAX_RUNS), positional backend. Brax 0.14.2 calls
         `jax.device_put_replicated`, which jax 0.11 removed; `_shim_device_put_replicated` rebuilds
         it from `jax.device_put` and a one-axis NamedSharding. A run stops at its wall-clock budget
         (its progress callback raises once the budget is spent; the curve so far is kept).
  ours   `tqc_jax.train.make_trainer` with a named preset (PRESETS) on a task and backend, until a
         wall-clock budget. Every iteration is timed to its end (one scalar read per iteration),
         evaluation (128 envs, deterministic, always 1000 steps as Brax's evaluator) runs every
         `--eval-every-s` seconds and its time COUNTS in the wall-clock, as in Brax. Recorded: compile
         time (init, iteration and evaluate compiled in threads as `tqc_jax.run` does; with
         `--sequential-compile` one after the other: the iteration's, then eval's; training starts once
         init and the iteration are compiled and evaluate, lowered while they compile, is compiled after
         them, beside training, the evaluations due meanwhile waiting for it, unless `--wait-for-eval-compile`), env steps/s of
         the whole loop, the median time of the iteration without its updates (`trainer.collect`: env
         stepping, buffer write, normaliser; compiled and timed after the budget) and of a learning
         iteration, so env share = t_env_iteration / t_full_iteration.
  probe  raw stepping at 4096 envs (random actions, 100-step jitted scan) through our wrappers with
         fresh resets (what training uses), and with the auto-reset taken out (pure stepping), so the
         cost of drawing a fresh initial state for every finished episode is visible.

Run (GPU machine; each group fits one 10-minute device call):
    python benchmarks/trainer_vs_brax.py brax --out $OUT
    python benchmarks/trainer_vs_brax.py ours --runs ant:A,ant:B,hopper:B --budget-s 90 --out $OUT
    python benchmarks/trainer_vs_brax.py probe --tasks ant,humanoid --backends positional,mjx --out $OUT
    python benchmarks/trainer_vs_brax.py plot DIR [DIR ...] --out DIR   # one PNG per task, here
A run spec is TASK:PRESET[/KEY=VALUE...][:BACKEND[:SEED]] (backend positional, swimmer's generalized, none for pendulum / auv, seed 0 unless given; each KEY a
TrainConfig or TQCConfig field replacing the preset's, e.g. ant:C/num_envs=1024/actor_lr=3e-4:mjx:1).
Times in the summary and the plot are when a return was known (`result_s`): with --eval-device cpu an
evaluation runs beside training and its return is known after the parameters it scored were trained
(`wall_s`); the goal column gives both.
CPU smoke test (tiny budgets; numbers mean nothing): add --quick.
Each run writes DIR/<name>.json (curve, timings, config, device, versions); the last lines printed
are a summary table.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import platform
import re
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

# Brax's training notebook (notebooks/training.ipynb): PPO ant and humanoid, SAC hopper. The notebook
# has no SAC ant preset; the SAC hopper settings are used for ant too (as the reference run).
_SAC_NOTEBOOK = dict(
    num_timesteps=6_553_600, num_evals=20, reward_scaling=30, episode_length=1000, normalize_observations=True,
    action_repeat=1, discounting=0.997, learning_rate=6e-4, num_envs=128, batch_size=512, grad_updates_per_step=64,
    max_devices_per_host=1, max_replay_size=1048576, min_replay_size=8192, seed=1,
)
BRAX_RUNS: dict[str, dict[str, Any]] = {
    "brax_sac_ant": dict(algo="sac", task="ant", budget_s=185,
                         kw=dict(_SAC_NOTEBOOK, num_timesteps=2_000_000, num_evals=40)),
    "brax_ppo_ant": dict(algo="ppo", task="ant", budget_s=115, kw=dict(
        num_timesteps=50_000_000, num_evals=30, reward_scaling=10, episode_length=1000, normalize_observations=True,
        action_repeat=1, unroll_length=5, num_minibatches=32, num_updates_per_batch=4, discounting=0.97,
        learning_rate=3e-4, entropy_cost=1e-2, num_envs=4096, batch_size=2048, seed=1)),
    "brax_ppo_humanoid": dict(algo="ppo", task="humanoid", budget_s=150, kw=dict(
        num_timesteps=50_000_000, num_evals=30, reward_scaling=0.1, episode_length=1000, normalize_observations=True,
        action_repeat=1, unroll_length=10, num_minibatches=32, num_updates_per_batch=8, discounting=0.97,
        learning_rate=3e-4, entropy_cost=1e-3, num_envs=2048, batch_size=1024, seed=1)),
    "brax_sac_hopper": dict(algo="sac", task="hopper", budget_s=100, kw=dict(_SAC_NOTEBOOK, num_evals=100)),
}

# Our presets. Networks: actor 2x256 throughout. TQC d counted per critic (the paper's d/M share).
PRESETS: dict[str, dict[str, Any]] = {
    # Brax-SAC-like loop (128 envs, 64 updates of 512 per vector step), N=2 small critics
    "A": dict(train=dict(num_envs=128, unroll_length=1, updates_per_step=64, batch_size=512,
                         warmup_steps=8192, learning_starts=8192),
              algo=dict(n_critics=2, critic_hidden=(256, 256), actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4)),
    # as A, Brax's learning rate
    "B": dict(train=dict(num_envs=128, unroll_length=1, updates_per_step=64, batch_size=512,
                         warmup_steps=8192, learning_starts=8192),
              algo=dict(n_critics=2, critic_hidden=(256, 256), actor_lr=6e-4, critic_lr=6e-4, alpha_lr=6e-4)),
    # more data and a bigger batch per update: 512 envs, 32 updates of 2048 per vector step
    "C": dict(train=dict(num_envs=512, unroll_length=1, updates_per_step=32, batch_size=2048,
                         warmup_steps=16384, learning_starts=16384),
              algo=dict(n_critics=2, critic_hidden=(256, 256), actor_lr=6e-4, critic_lr=6e-4, alpha_lr=6e-4)),
    # C with LayerNorm critics and 3-step returns (configs/env/ant.yaml since session 12)
    "E": dict(train=dict(num_envs=512, unroll_length=1, updates_per_step=32, batch_size=2048,
                         warmup_steps=16384, learning_starts=16384, n_step=3),
              algo=dict(n_critics=2, critic_hidden=(256, 256), actor_lr=6e-4, critic_lr=6e-4, alpha_lr=6e-4,
                        critic_layer_norm=True)),
    # E with twice the envs at half the updates per vector step (2048-batch updates per env step quartered, 1/16 to
    # 1/64: replay ratio 32 instead of 128) and learning rates 1e-3 (session 38, H200, eval_device=cpu, five seeds:
    # >= 6,800 trained by 60 s in 4 of 5, known by 60 s in 1 of 5; not yet against E in the same call)
    "F": dict(train=dict(num_envs=1024, unroll_length=1, updates_per_step=16, batch_size=2048,
                         warmup_steps=16384, learning_starts=16384, n_step=3),
              algo=dict(n_critics=2, critic_hidden=(256, 256), actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3,
                        critic_layer_norm=True)),
    # the paper's critics (N=5, 3x512) in the loop of A
    "D": dict(train=dict(num_envs=128, unroll_length=1, updates_per_step=64, batch_size=512,
                         warmup_steps=8192, learning_starts=8192),
              algo=dict(n_critics=5, critic_hidden=(512, 512, 512), actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4)),
}
D_PER_CRITIC = {"ant": 2, "humanoid": 2, "hopper": 5, "walker2d": 2, "halfcheetah": 0}
EVAL_ENVS = 128
QUICK_EVAL_ENVS = 4  # --quick's


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "flax", "optax", "brax", "mujoco", "mujoco-mjx"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


def _device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '?')}"


def _git_commit() -> str:
    """HEAD of the checkout it runs in. On the device machine that can be stale git metadata (session 12's
    JSONs named a commit two behind the tree), so results also carry `source_hash`, which is the tree's own."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except Exception:  # the device copy may have no .git
        return os.environ.get("TQC_COMMIT", "unknown")


def _shim_device_put_replicated() -> bool:
    """jax 0.11 dropped `jax.device_put_replicated`; Brax 0.14.2's trainers still call it."""
    import jax
    import numpy as np

    if hasattr(jax, "device_put_replicated"):
        return False

    def device_put_replicated(x, devices):
        sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("d",)),
                                              jax.sharding.PartitionSpec("d"))
        return jax.tree.map(lambda a: jax.device_put(np.stack([np.asarray(a)] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated
    return True


class _Budget(Exception):
    pass


# ----------------------------------------------------------------------------------------- children


def child_brax(name: str, quick: bool, budget: float | None = None) -> dict:
    t0 = time.perf_counter()
    shimmed = _shim_device_put_replicated()
    from brax import envs as brax_envs
    from brax.training.agents.ppo import train as ppo
    from brax.training.agents.sac import train as sac

    spec = BRAX_RUNS[name]
    kw = dict(spec["kw"])
    budget = budget or spec["budget_s"]
    if quick:
        budget = 60
        kw.update(num_timesteps=20_000, num_evals=3, num_envs=16, episode_length=50)
        kw.update(batch_size=16, num_minibatches=4) if spec["algo"] == "ppo" else kw.update(
            grad_updates_per_step=2, min_replay_size=64, max_replay_size=20_000, batch_size=32)
    env = brax_envs.get_environment(spec["task"], backend="positional")
    curve: list[dict] = []

    def progress(num_steps, metrics):
        now = time.perf_counter() - t0
        if "eval/episode_reward" in metrics:
            curve.append(dict(wall_s=now, env_steps=int(num_steps), eval_return=float(metrics["eval/episode_reward"]),
                              eval_return_std=float(metrics.get("eval/episode_reward_std", float("nan")))))
            print(f"[{name}] {now:7.1f}s steps {int(num_steps):>10,} return {curve[-1]['eval_return']:9.1f}", flush=True)
        if now > budget:
            raise _Budget

    train = (sac.train if spec["algo"] == "sac" else ppo.train)
    stopped = "finished"
    try:
        train(environment=env, progress_fn=progress, **kw)
    except _Budget:
        stopped = f"budget {budget}s"
    return dict(name=name, impl=f"brax {spec['algo']}", task=spec["task"], backend="positional", kw=kw,
                budget_s=budget, stopped=stopped, curve=curve, shim_device_put_replicated=shimmed)


def _parse_spec(spec: str) -> tuple[str, str, str, int]:
    parts = spec.split(":")
    if len(parts) < 2 or len(parts) > 4:
        raise SystemExit(f"run spec {spec!r} is invalid: TASK:PRESET[/KEY=VALUE...][:BACKEND[:SEED]]")
    task, preset = parts[0], parts[1]
    # Brax tasks default to positional (swimmer to the one backend it has); pendulum and auv have no backend
    from envs.brax_envs import BRAX_ENVS, ONLY_BACKEND

    default = ONLY_BACKEND.get(task, "positional") if task in BRAX_ENVS else None
    backend = parts[2] if len(parts) > 2 and parts[2] else default
    seed = int(parts[3]) if len(parts) > 3 else 0
    _preset_settings(preset)  # an unknown preset or setting fails here, before any run starts
    return task, preset, backend, seed


def _preset_settings(preset: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(train kwargs, algo kwargs) of `NAME[/KEY=VALUE...]`: the named preset with settings replaced, each
    KEY a TrainConfig or TQCConfig field, e.g. `C/num_envs=1024/updates_per_step=16/actor_lr=3e-4` (a tuning
    sweep's variants without a new preset each; the result's `preset` keeps the whole string)."""
    import dataclasses

    from tqc_jax.config import TQCConfig
    from tqc_jax.train import TrainConfig

    name, *overrides = preset.split("/")
    if name not in PRESETS:
        raise SystemExit(f"preset {name!r} is unknown: one of {sorted(PRESETS)}")
    train_kw, algo_kw = dict(PRESETS[name]["train"]), dict(PRESETS[name]["algo"])
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    algo_fields = {f.name for f in dataclasses.fields(TQCConfig)}
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key or not text:
            raise SystemExit(f"preset setting {item!r} in {preset!r} is invalid: write KEY=VALUE")
        if key not in train_fields | algo_fields:
            raise SystemExit(f"preset setting {key!r} in {preset!r} is unknown: a TrainConfig field "
                             f"{sorted(train_fields)} or a TQCConfig field {sorted(algo_fields)}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise SystemExit(f"preset setting {key}={text!r} is invalid: the value must be a Python literal "
                             "(a number, True/False, a tuple such as (256,256))")
        (train_kw if key in train_fields else algo_kw)[key] = value
    return train_kw, algo_kw


# the training envs' reset of our runs: the configs' choice for these tasks (configs/env/*.yaml `reset`); the
# results of 2026-12-13 before session 7 were measured with "fresh" (every reset drew a new initial state)
DEFAULT_RESET = "pool"


def build_ours(spec: str, quick: bool, reset: str = DEFAULT_RESET, eval_device: str | None = None,
               eval_shards: int | str = "auto") -> tuple:
    """(task, preset, backend, seed, train kwargs, algo kwargs, TrainConfig, env, trainer) of a run spec:
    the preset's trainer on the task's envs (128 eval envs), evaluation of Brax's fixed length; `eval_device`
    "cpu": evaluation on the host's CPU beside training (`tqc_jax.train.BackgroundEvaluator`, eval_device=cpu)."""
    import jax

    import envs
    from tqc_jax.config import TQCConfig
    from tqc_jax.run import eval_placement
    from tqc_jax.tqc import make_tqc
    from tqc_jax.train import TrainConfig, make_trainer

    task, preset_name, backend, seed = _parse_spec(spec)
    preset_train, preset_algo = _preset_settings(preset_name)
    train_kw = dict(dict(total_env_steps=10**9, buffer_capacity=1_000_000), **preset_train, seed=seed)
    algo_kw = dict(dict(n_dropped_per_critic=D_PER_CRITIC.get(task, 2)), **preset_algo)
    episode_length, eval_envs = 1000, EVAL_ENVS
    if quick:
        train_kw.update(num_envs=8, updates_per_step=2, batch_size=32, warmup_steps=64, learning_starts=64,
                        buffer_capacity=20_000)
        algo_kw.update(critic_hidden=(32, 32), actor_hidden=(32, 32))
        episode_length, eval_envs = 50, QUICK_EVAL_ENVS
    cfg = TrainConfig(**train_kw)
    env = envs.make(task, cfg.num_envs, episode_length=episode_length, backend=backend, reset=reset)
    device, shards = eval_placement(eval_device, eval_shards, eval_envs)  # as tqc_jax.run's eval_shards
    with jax.default_device(device):
        eval_env = envs.make(task, eval_envs // shards, episode_length=episode_length, backend=backend)
    agent = make_tqc(TQCConfig(**algo_kw), env.observation_size, env.action_size)
    # Brax's evaluator always unrolls the whole episode length: so does ours here, like for like
    trainer = make_trainer(env, eval_env, agent, cfg, eval_episode_length=episode_length, eval_early_exit=False,
                           eval_device=device, eval_shards=shards)
    return task, preset_name, backend, seed, train_kw, algo_kw, cfg, env, trainer


def child_ours(spec: str, budget: float, eval_every_s: float, quick: bool, cache: str | None = None,
               concurrent_compile: bool = True, reset: str = DEFAULT_RESET, background_eval: bool = True,
               eval_device: str | None = None, eval_shards: int | str = "auto") -> dict:
    t0 = time.perf_counter()
    import jax
    import numpy as np

    import envs  # noqa: F401 - imported here, so import_s counts it
    from tqc_jax import buffer
    from tqc_jax.run import use_compilation_cache
    from tqc_jax.tqc import make_tqc  # noqa: F401 - as envs
    from tqc_jax.train import compile_concurrently, ready

    cache_entries = None
    if cache:  # a seed sweep's later runs: programs come from the persistent cache the earlier ones filled
        use_compilation_cache(cache)
        cache_entries = len(list(Path(cache).expanduser().glob("*-cache")))
    t_import = time.perf_counter() - t0

    task, preset_name, backend, seed, train_kw, algo_kw, cfg, env, trainer = build_ours(spec, quick, reset, eval_device,
                                                                                        eval_shards)
    t_envs = time.perf_counter() - t0 - t_import
    eval_key = jax.random.key(10_000 + seed)
    eval_ready_s = None  # when evaluate's compile ended, from the start (background compile only)
    compile_timings: dict = {}  # each program's lowered / compiled time from compile_concurrently's start
    if concurrent_compile:  # as `tqc_jax.run` does: init and the iteration at once, evaluate after them, beside training
        tc = time.perf_counter()
        compiled = compile_concurrently(trainer, jax.random.key(seed), wait_for_evaluate=not background_eval,
                                        timings=compile_timings)
        compile_s, eval_compile_s = time.perf_counter() - tc, 0.0  # eval's compile is inside compile_s or behind it
        state = compiled.init(jax.random.key(seed))
        jax.block_until_ready(state)
        iteration, evaluate = compiled.iteration, compiled.evaluate
        t_built = time.perf_counter() - t0 - compile_s
    else:  # one after the other (the H200 figures of 2026-12-13 were measured so)
        state = trainer.init(jax.random.key(seed))
        jax.block_until_ready(state)
        t_built = time.perf_counter() - t0
        tc = time.perf_counter()
        iteration = trainer.iteration.lower(state).compile()
        compile_s = time.perf_counter() - tc
        tc = time.perf_counter()
        lowered = trainer.evaluate.lower(state.agent, state.obs_stats, eval_key)
        if eval_device:
            trainer.evaluate.set_compiled(lowered.compile())
            evaluate = trainer.evaluate
        else:
            evaluate = lowered.compile()
        eval_compile_s = time.perf_counter() - tc
    memory = dict(jax.devices()[0].memory_stats() or {})
    example = (np.zeros(env.observation_size), np.zeros(env.action_size), np.zeros(()), np.zeros(()),
               np.zeros(env.observation_size))
    buffer_gb = buffer.size_bytes(cfg.buffer_capacity, example) / 1e9

    curve: list[dict] = []
    env_iter_times: list[float] = []
    full_iter_times: list[float] = []
    eval_time = 0.0
    train_returns: list[tuple[float, float]] = []
    next_eval = time.perf_counter() - t0  # evaluate the initial policy too
    if quick:  # CPU compile times dwarf a smoke-test budget: count it from here
        budget += next_eval
    steps = 0
    background = hasattr(evaluate, "submit")  # eval_device: evaluations run beside training, one at a time
    running = None  # (future, wall_s at the snapshot, env steps) of the background evaluation under way

    def take(result: dict, snapshot_s: float, at_steps: int) -> None:
        """A curve point: `wall_s` when the evaluated parameters were the training state's (in line, the time
        after the evaluation, as Brax's), `result_s` when the evaluation's result was known."""
        now_s = time.perf_counter() - t0
        curve.append(dict(wall_s=snapshot_s, result_s=now_s, env_steps=at_steps, eval_s=result.get("eval_s"),
                          eval_return=float(result["eval_return_mean"]),
                          eval_return_std=float(result["eval_return_std"]),
                          eval_length=float(result["eval_length_mean"])))
        print(f"[{spec}] {snapshot_s:7.1f}s steps {at_steps:>10,} return {curve[-1]['eval_return']:9.1f}"
              f" ± {curve[-1]['eval_return_std']:.0f}" + (f" (known at {now_s:.1f}s)" if background else ""),
              flush=True)

    while True:
        now = time.perf_counter() - t0
        if eval_ready_s is None and ready(evaluate):
            eval_ready_s = now
        if background:  # the evaluation's own clock is its thread's; the loop only submits and collects
            if running is not None and (running[0].done() or now >= budget):
                te = time.perf_counter()
                result = running[0].result()  # at the budget's end, the one under way is waited for
                eval_time += time.perf_counter() - te
                take(result, running[1], running[2])
                running = None
            if running is None and (now >= next_eval or now >= budget):
                te = time.perf_counter()
                future = evaluate.submit(state.agent, state.obs_stats, jax.random.fold_in(eval_key, steps))
                eval_time += time.perf_counter() - te  # the copy to the CPU: what the loop pays
                running = (future, time.perf_counter() - t0, steps)
                next_eval = time.perf_counter() - t0 + eval_every_s
            if now >= budget:
                if running is not None:
                    take(running[0].result(), running[1], running[2])
                break
        # an evaluation due while evaluate still compiles in the background waits for it, training on
        # (only the budget's last one waits for the compile)
        elif (now >= next_eval and eval_ready_s is not None) or now >= budget:
            te = time.perf_counter()
            result = jax.device_get(evaluate(state.agent, state.obs_stats, jax.random.fold_in(eval_key, steps)))
            eval_time += time.perf_counter() - te
            curve.append(dict(wall_s=time.perf_counter() - t0, env_steps=steps,
                              eval_return=float(result["eval_return_mean"]),
                              eval_return_std=float(result["eval_return_std"]),
                              eval_length=float(result["eval_length_mean"])))
            print(f"[{spec}] {curve[-1]['wall_s']:7.1f}s steps {steps:>10,} return {curve[-1]['eval_return']:9.1f}"
                  f" ± {curve[-1]['eval_return_std']:.0f}", flush=True)
            next_eval = time.perf_counter() - t0 + eval_every_s
            if now >= budget:
                break
        ti = time.perf_counter()
        state, metrics = iteration(state)
        learning, steps, ret, critic_loss = jax.device_get(
            (metrics["learning"], metrics["env_steps"], metrics["episode_return"], metrics["critic_loss"]))
        dt = time.perf_counter() - ti
        steps = int(steps)
        (full_iter_times if learning else env_iter_times).append(dt)
        if np.isfinite(ret):
            train_returns.append((time.perf_counter() - t0, float(ret)))
        if not np.all(np.isfinite(critic_loss)):
            print(f"[{spec}] non-finite critic loss at step {steps}", flush=True)
            break
    total = time.perf_counter() - t0
    peak = dict(jax.devices()[0].memory_stats() or {})

    def med(xs):
        xs = xs[1:] if len(xs) > 3 else xs  # the first call after compile pays one-off costs
        return float(np.median(xs)) if xs else float("nan")

    # the env share: the iteration without its updates (trainer.collect), compiled and timed after the budget,
    # outside every figure above; warm-up iterations compute their updates too (no lax.cond), so they cannot tell it
    tc = time.perf_counter()
    collect = trainer.collect.lower(state).compile()
    collect_compile_s = time.perf_counter() - tc
    collect_times = []
    for _ in range(8):
        ti = time.perf_counter()
        state, _ = jax.block_until_ready(collect(state))
        collect_times.append(time.perf_counter() - ti)
    t_env, t_full = med(collect_times), med(full_iter_times)
    learn_wall = float(np.sum(full_iter_times))
    return dict(
        name=f"ours_{task}_{preset_name}_{backend or 'jax'}_s{seed}", impl="tqc_jax", task=task, preset=preset_name,
        backend=backend, seed=seed, train_cfg=train_kw, algo_cfg={k: list(v) if isinstance(v, tuple) else v
                                                                   for k, v in algo_kw.items()},
        replay_ratio=cfg.replay_ratio, budget_s=budget, wall_s=total, build_s=t_built, import_s=t_import,
        envs_and_trainer_s=t_envs, init_s=t_built - t_import - t_envs, compilation_cache=cache,
        compile_mode="concurrent" if concurrent_compile else "sequential", reset=reset,  # earlier files: fresh
        eval_device=eval_device,  # None: in line on the training device (every file before session 23)
        eval_shards=getattr(evaluate, "shards", 1), eval_threads=getattr(evaluate, "threads", 1),
        eval_shards_setting=eval_shards,  # --eval-shards: auto or the number given
        background_eval_compile=background_eval and concurrent_compile, eval_ready_s=eval_ready_s,  # earlier: waited
        compile_timings=compile_timings,  # filled in by the background thread too (evaluate's, when it ends)
        cache_entries_at_start=cache_entries, compile_s=compile_s,
        eval_compile_s=eval_compile_s, eval_time_s=eval_time, iterations=len(env_iter_times) + len(full_iter_times),
        env_steps=steps, env_steps_per_s_wall=steps / total,
        env_steps_per_s_loop=steps / max(float(np.sum(env_iter_times)) + learn_wall, 1e-9),
        t_env_iteration_s=t_env, t_full_iteration_s=t_full, collect_compile_s=collect_compile_s,
        t_warmup_iteration_s=med(env_iter_times), env_share=t_env / t_full if t_full == t_full else None,
        updates_per_s=cfg.updates_per_iteration / t_full if t_full == t_full else None,
        buffer_gb=buffer_gb, memory_after_compile=memory, memory_at_end=peak, curve=curve,
        train_returns=train_returns[:: max(1, len(train_returns) // 300)],
    )


def child_probe(task: str, backend: str, num_envs: int, quick: bool) -> dict:
    import jax

    import envs
    from envs.wrappers import EpisodeWrapper, VmapWrapper

    steps = 100 if not quick else 5
    num_envs = num_envs if not quick else 8
    auto = envs.make(task, num_envs, episode_length=1000, backend=backend)
    pool = envs.make(task, num_envs, episode_length=1000, backend=backend, reset="pool")
    plain = VmapWrapper(EpisodeWrapper(envs.make_single(task, backend), 1000), num_envs)
    out = dict(name=f"probe_{task}_{backend}", impl="probe", task=task, backend=backend, num_envs=num_envs,
               steps=steps)
    for label, env in (("fresh_reset", auto), ("pool_reset", pool), ("no_reset", plain)):
        def roll(state, key):
            def body(carry, k):
                action = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
                return env.step(carry, action), None

            state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
            return state

        state = jax.jit(env.reset)(jax.random.key(0))
        tc = time.perf_counter()
        fn = jax.jit(roll).lower(state, jax.random.key(1)).compile()
        compile_s = time.perf_counter() - tc
        state = jax.block_until_ready(fn(state, jax.random.key(1)))
        times = []
        for i in range(5):
            t = time.perf_counter()
            state = jax.block_until_ready(fn(state, jax.random.key(2 + i)))
            times.append(time.perf_counter() - t)
        best = sorted(times)[len(times) // 2]
        out[label] = dict(steps_per_s=num_envs * steps / best, compile_s=compile_s, median_call_s=best)
    out["reset_overhead"] = out["no_reset"]["steps_per_s"] / out["fresh_reset"]["steps_per_s"] - 1
    out["pool_reset_overhead"] = out["no_reset"]["steps_per_s"] / out["pool_reset"]["steps_per_s"] - 1
    return out


# ------------------------------------------------------------------------------------------- parent


def _run_child(args_list: list[str], out: Path, name: str, timeout: float) -> dict | None:
    cmd = [sys.executable, __file__, "_child", *args_list, "--out", str(out)]
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, timeout=timeout, cwd=ROOT, capture_output=False)
        rc = proc.returncode
    except subprocess.TimeoutExpired:
        rc = "timeout"
    path = out / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    print(f"[{name}] failed (rc={rc}) after {time.perf_counter() - t:.0f}s", flush=True)
    return None


def _eval_shards_arg(value: str) -> int | str:
    """--eval-shards: auto or a positive whole number (whether it divides the eval envs is checked before the runs)."""
    if value == "auto":
        return value
    if not value.isdigit() or int(value) < 1:
        raise argparse.ArgumentTypeError(f"{value!r} is invalid: must be auto or a positive whole number")
    return int(value)


def _child_main(argv: list[str]) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("kind")
    p.add_argument("what")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--budget-s", type=float, default=None)
    p.add_argument("--eval-every-s", type=float, default=5.0)
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--compilation-cache", default=None)
    p.add_argument("--name", default=None)
    p.add_argument("--sequential-compile", action="store_true")
    p.add_argument("--reset", default=DEFAULT_RESET, choices=["fresh", "pool"])
    p.add_argument("--wait-for-eval-compile", action="store_true")
    p.add_argument("--eval-device", default=None, choices=["cpu"])
    p.add_argument("--eval-shards", default="auto", type=_eval_shards_arg)
    a = p.parse_args(argv)
    try:
        if a.kind == "brax":
            result = child_brax(a.what, a.quick, a.budget_s)
        elif a.kind == "ours":
            result = child_ours(a.what, a.budget_s, a.eval_every_s, a.quick, a.compilation_cache,
                                concurrent_compile=not a.sequential_compile, reset=a.reset,
                                background_eval=not a.wait_for_eval_compile, eval_device=a.eval_device,
                                eval_shards=a.eval_shards)
        else:
            task, backend = a.what.split(":")
            result = child_probe(task, backend, a.num_envs, a.quick)
    except Exception:
        traceback.print_exc()
        raise SystemExit(1)
    from source_hash import source_hash

    result.update(device=_device(), versions=_versions(), commit=_git_commit(), source_hash=source_hash(ROOT),
                  date=time.strftime("%Y-%m-%d"))
    name = result["name"] if a.kind != "ours" else (a.name or a.what.replace(":", "_"))
    result["file"] = name
    (a.out / f"{name}.json").write_text(json.dumps(result, indent=1))


def _first_time(curve: list[dict], threshold: float, key: str = "wall_s") -> float | None:
    """`key` of the first curve point at or above `threshold` (`result_s`: when a background evaluation's
    result was known; in line, that is `wall_s`)."""
    for point in curve:
        if point["eval_return"] >= threshold:
            return point.get(key, point["wall_s"])
    return None


def _known_s(point: dict) -> float:
    """When the point's return was known: `result_s` (a background evaluation's), else `wall_s` (in line and
    Brax: the time after the evaluation)."""
    return point.get("result_s", point["wall_s"])


def _best_by(curve: list[dict], t: float) -> float | None:
    """The best return known by `t` s from start."""
    vals = [p["eval_return"] for p in curve if _known_s(p) <= t]
    return max(vals) if vals else None


# issue 3's time-to-return goals: (return, seconds from start)
GOALS = {"ant": (6800, 60), "humanoid": (3600, 50)}


def _eval_label(r: dict) -> str:
    """A run's evaluation in its summary and plot labels: ` (cpu eval)`, with ` in N shards` where --eval-shards set
    them (not auto), so runs of one spec that differ only there are told apart."""
    if not r.get("eval_device"):
        return ""
    shards = r.get("eval_shards_setting", "auto")  # files before session 38: auto
    return f" ({r['eval_device']} eval" + (f" in {r['eval_shards']} shards)" if shards != "auto" else ")")


def summary(results: list[dict]) -> str:
    lines = ["| run | task | env steps | wall s | first eval s | compile s | steps/s (loop) | env share | best ≤60 s | "
             "best ≤120 s | best | t(≥90% of brax best) | t(≥goal) s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    brax_best = {}
    for r in results:
        if r.get("impl", "").startswith("brax") and r["curve"]:
            brax_best[(r["task"], r["impl"])] = max(p["eval_return"] for p in r["curve"])
    for r in results:
        if r.get("impl") == "probe":
            continue
        curve = r.get("curve") or []
        best = max((p["eval_return"] for p in curve), default=None)
        last = curve[-1] if curve else {}
        ref = max((v for (task, _), v in brax_best.items() if task == r["task"]), default=None)
        hit = _first_time(curve, 0.9 * ref, "result_s") if ref else None

        def f(x, fmt="{:,.0f}"):
            return fmt.format(x) if isinstance(x, (int, float)) and x == x else "–"

        lines.append("| " + " | ".join([
            r.get("file", r["name"]) + (f" ({r.get('reset', 'fresh')} reset)" if r.get("impl") == "tqc_jax" else "")
            + _eval_label(r), r["task"],
            f(last.get("env_steps")), f(last.get("wall_s"), "{:.0f}"),
            f(_known_s(curve[0]) if curve else None, "{:.1f}"), f(r.get("compile_s"), "{:.1f}"), f(r.get("env_steps_per_s_loop")),
            f(r.get("env_share"), "{:.0%}"), f(_best_by(curve, 60)), f(_best_by(curve, 120)), f(best),
            f(hit, "{:.0f}"),
            (f"{f(_first_time(curve, GOALS[r['task']][0]), '{:.1f}')}"
             + (f", known {f(_first_time(curve, GOALS[r['task']][0], 'result_s'), '{:.1f}')}"
                if r.get("eval_device") else "")
             + f" (goal {GOALS[r['task']][0]:,} by {GOALS[r['task']][1]} s)") if r["task"] in GOALS else "–",
        ]) + " |")
    probes = [r for r in results if r.get("impl") == "probe"]
    if probes:
        lines += ["", "| probe | envs | steps/s fresh reset | steps/s pool reset | steps/s no reset | reset overhead "
                  "fresh / pool | compile s fresh / pool / no reset |", "|---|---|---|---|---|---|---|"]
        for r in probes:
            pool = r.get("pool_reset")  # absent in results written before the pool existed
            lines.append(f"| {r['task']} {r['backend']} | {r['num_envs']} | {r['fresh_reset']['steps_per_s']:,.0f} | "
                         f"{pool['steps_per_s'] if pool else float('nan'):,.0f} | {r['no_reset']['steps_per_s']:,.0f} | "
                         f"{r['reset_overhead']:+.0%} / {r.get('pool_reset_overhead', float('nan')):+.0%} | "
                         f"{r['fresh_reset']['compile_s']:.1f} / {pool['compile_s'] if pool else float('nan'):.1f} / "
                         f"{r['no_reset']['compile_s']:.1f} |")
    return "\n".join(lines)


def plot(results: list[dict], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for task in sorted({r["task"] for r in results if r.get("curve")}):
        cards = sorted({r.get("device", "?") for r in results if r.get("task") == task and r.get("curve")})
        mixed = len(cards) > 1  # runs from different cards: each curve says which
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for r in sorted((r for r in results if r.get("task") == task and r.get("curve")), key=lambda r: r["file"]):
            xs = [_known_s(p) for p in r["curve"]]
            ys = [p["eval_return"] for p in r["curve"]]
            style = "--" if r["impl"].startswith("brax") else "-"
            label = r["file"] + _eval_label(r)  # as the summary's
            ax.plot(xs, ys, style, marker=".", label=label + (f" ({r.get('device', '?')})" if mixed else ""))
        ax.set_xlabel("wall-clock from start until the return was known, s (compilation and evaluation included)")
        ax.set_ylabel("eval return (deterministic, mean of episodes)")
        ax.set_title(f"{task}: return vs wall-clock ({', '.join(cards) if cards else '?'})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / f"return_vs_time_{task}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: list[str]) -> None:
    if argv and argv[0] == "_child":
        return _child_main(argv[1:])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("group", choices=["brax", "ours", "probe", "plot"])
    p.add_argument("dirs", nargs="*", type=Path, help="plot: result directories to read")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--runs", default="ant:A", help="ours: comma-separated TASK:PRESET[/KEY=VALUE...][:BACKEND[:SEED]]")
    p.add_argument("--brax-runs", default=",".join(BRAX_RUNS))
    p.add_argument("--brax-budget-s", type=float, default=None, help="brax: one wall-clock budget for every run")
    p.add_argument("--budget-s", type=float, default=90)
    p.add_argument("--eval-every-s", type=float, default=5.0)
    p.add_argument("--tasks", default="ant,humanoid")
    p.add_argument("--backends", default="positional,mjx")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--compilation-cache", default=None,
                   help="ours: JAX's persistent compilation cache directory for every run (a repeated spec "
                        "then shows a seed sweep's later runs; its files are named SPEC_2, SPEC_3, ...)")
    p.add_argument("--sequential-compile", action="store_true",
                   help="ours: compile init, the iteration and evaluate one after the other (before 1fb2885) "
                        "instead of at once as tqc_jax.run does")
    p.add_argument("--reset", default=DEFAULT_RESET, choices=["fresh", "pool"],
                   help="ours: the training envs' reset (envs.make's `reset`): a fresh initial state at every "
                        "reset, or a random one of a pool drawn at the start (no reset compiled into the step)")
    p.add_argument("--wait-for-eval-compile", action="store_true",
                   help="ours: start training only once evaluate is compiled too (before this option existed, "
                        "always); by default training starts when init and the iteration are, as in tqc_jax.run")
    p.add_argument("--eval-device", default=None, choices=["cpu"],
                   help="ours: evaluate on the host's CPU in a thread beside training (eval_device=cpu); a curve "
                        "point's wall_s is then when its parameters were trained, result_s when its return was known")
    p.add_argument("--eval-shards", default="auto", type=_eval_shards_arg,
                   help="ours, with --eval-device cpu: the evaluation's shards, each in its own thread (tqc_jax.run's "
                        "eval_shards; auto: at most half the host's cores, 8 of 16 envs for 128 on 16 cores)")
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    results = []
    extra = ["--quick"] if a.quick else []
    if a.group == "brax":
        for name in a.brax_runs.split(","):
            budget = 60 if a.quick else (a.brax_budget_s or BRAX_RUNS[name]["budget_s"])
            r = _run_child(["brax", name, "--budget-s", str(budget), *extra], a.out, name, timeout=budget + 120)
            results += [r] if r else []
    elif a.group == "ours":
        seen: dict[str, int] = {}
        cache = ["--compilation-cache", a.compilation_cache] if a.compilation_cache else []
        cache += ["--sequential-compile"] if a.sequential_compile else []
        cache += ["--reset", a.reset]
        cache += ["--wait-for-eval-compile"] if a.wait_for_eval_compile else []
        cache += ["--eval-device", a.eval_device] if a.eval_device else []
        cache += ["--eval-shards", str(a.eval_shards)] if a.eval_shards != "auto" else []
        if a.eval_shards != "auto":  # checked here, before any run starts, as tqc_jax.run checks it
            if not a.eval_device and a.eval_shards > 1:
                raise SystemExit(f"--eval-shards {a.eval_shards} needs --eval-device cpu: an evaluation in line "
                                 "runs in one piece")
            eval_envs = QUICK_EVAL_ENVS if a.quick else EVAL_ENVS
            if eval_envs % a.eval_shards:
                raise SystemExit(f"--eval-shards {a.eval_shards} is invalid: must be auto or a positive divisor of "
                                 f"the {eval_envs} eval envs")
        for spec in a.runs.split(","):
            _parse_spec(spec)
            seen[spec] = seen.get(spec, 0) + 1
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", spec.replace(":", "_")) + (f"_{seen[spec]}" if seen[spec] > 1 else "")
            r = _run_child(["ours", spec, "--budget-s", str(a.budget_s), "--eval-every-s", str(a.eval_every_s),
                            "--name", name, *cache, *extra], a.out, name, timeout=a.budget_s + 150)
            results += [r] if r else []
    elif a.group == "probe":
        for task in a.tasks.split(","):
            for backend in a.backends.split(","):
                name = f"probe_{task}_{backend}"
                r = _run_child(["probe", f"{task}:{backend}", "--num-envs", str(a.num_envs), *extra], a.out, name,
                               timeout=300)
                results += [r] if r else []
    else:
        for d in a.dirs:
            results += [json.loads(path.read_text()) for path in sorted(d.glob("*.json"))]
        for path in plot(results, a.out):
            print("wrote", path)
    table = summary(results)
    (a.out / f"summary_{a.group}.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main(sys.argv[1:])
