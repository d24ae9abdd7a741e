"""Evaluate's compile with the auto-reset stepped (as before b1edab5) vs without it (one-off script, CPU, 2026-12-13)."""
import sys, time, jax
from pathlib import Path
ROOT = Path(__file__).resolve().parents[3]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
import envs
from envs.wrappers import Wrapper
from tqc_jax.config import TQCConfig
from tqc_jax.tqc import make_tqc
from tqc_jax.train import TrainConfig, make_trainer
task = sys.argv[1]; early = sys.argv[2] == "early"
jax.config.update("jax_enable_compilation_cache", False)
env = envs.make(task, 16, backend="positional")
eval_env = envs.make(task, 128, backend="positional")
agent = make_tqc(TQCConfig(n_critics=2, critic_hidden=(256, 256)), env.observation_size, env.action_size)
cfg = TrainConfig(num_envs=16, batch_size=256, buffer_capacity=10000, warmup_steps=0, learning_starts=0)
for label, e in (("with the auto-reset (before)", Wrapper(eval_env)), ("without_autoreset (now)", eval_env),
                 ("with the auto-reset (before), again", Wrapper(eval_env))):
    tr = make_trainer(env, e, agent, cfg, eval_episode_length=1000, eval_early_exit=early)
    s = jax.eval_shape(tr.init, jax.random.key(0))
    t = time.perf_counter(); tr.evaluate.lower(s.agent, s.obs_stats, jax.random.key(1)).compile()
    print(task, "early exit" if early else "fixed 1000 steps", label, round(time.perf_counter() - t, 1), flush=True)
