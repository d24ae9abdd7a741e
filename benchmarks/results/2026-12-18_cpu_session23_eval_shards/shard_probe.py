"""Session 23 (2-core CPU): what one evaluation of ant's 128 eval envs costs on the CPU as one call, and split into
shards stepped one after the other or in threads (tqc_jax.train.BackgroundEvaluator's eval_shards). 100-step
episodes (eval_early_exit=False, Brax's fixed length), the presets' 2x256 actor at its initial weights; median of
3 evaluations after a compiling one.  python benchmarks/results/2026-12-18_cpu_session23_eval_shards/shard_probe.py"""
import statistics

import jax

import envs
from tqc_jax.config import TQCConfig
from tqc_jax.tqc import make_tqc
from tqc_jax.train import BackgroundEvaluator, TrainConfig, make_trainer

STEPS, ENVS = 100, 128
cpu = jax.devices("cpu")[0]
cfg = TrainConfig(num_envs=2, total_env_steps=10**6, buffer_capacity=1_000, batch_size=8, updates_per_step=1)
env = envs.make("ant", 2, episode_length=STEPS, backend="positional")
agent = make_tqc(TQCConfig(n_critics=2, critic_hidden=(32, 32), actor_hidden=(256, 256)), env.observation_size,
                 env.action_size)
print(f"jax {jax.__version__}, {ENVS} ant eval envs, {STEPS} steps an evaluation")
print("| shards x envs | threads | ms per vector step |\n|---|---|---|")
for shards, threads in [(1, 1), (2, 1), (2, 2), (4, 1), (4, 2), (8, 1), (8, 2)]:
    eval_env = envs.make("ant", ENVS // shards, episode_length=STEPS, backend="positional")
    trainer = make_trainer(env, eval_env, agent, cfg, eval_episode_length=STEPS, eval_early_exit=False,
                           eval_device=cpu, eval_shards=shards)
    evaluator = BackgroundEvaluator(trainer.evaluate.jitted, cpu, shards, threads)
    state = trainer.init(jax.random.key(0))
    evaluator(state.agent, state.obs_stats, jax.random.key(0))
    times = [evaluator(state.agent, state.obs_stats, jax.random.key(i))["eval_s"] for i in range(1, 4)]
    print(f"| {shards} x {ENVS // shards} | {threads} | {statistics.median(times) * 1000 / STEPS:.1f} |", flush=True)
