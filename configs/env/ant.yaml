# @package _global_
# Brax ant, tuned: preset C of benchmarks/trainer_vs_brax.py, the best of the four presets tried (H200,
# 2026-12-13, 3 seeds: 3000 reached at 62-64 s, 4040-4955 by 70 s; Brax SAC 86 s, Brax PPO 85 s; BENCHMARKS.md).
# With the pool reset on one H100, best by 60 s: 4,926-5,870 over four seeds (warm cache; session 9).
# N = 2 critics 2x256 (not the paper's 5 x 3x512); d = 2 per critic as the paper's ant.
# Since session 12, C with LayerNorm critics and 3-step returns (H100, warm cache, best by 60 s): LayerNorm
# alone 5,434-5,990 over 3 seeds; with n_step 3, 6,481 (warm) and 5,520 (cold) over 2 seeds, and faster per
# env step in both (BENCHMARKS.md, session 12): preset E of benchmarks/trainer_vs_brax.py.
# algo.critic_layer_norm=false n_step=1 gives preset C back.
env:
  name: ant
  episode_length: 1000
  backend: positional
  reset: pool   # an ended env restarts from a random one of the num_envs initial states drawn at start: no reset in the compiled step (envs/wrappers.py; "fresh" draws anew)
  action_repeat: 1
total_env_steps: 5000000
num_envs: 512
unroll_length: 1
updates_per_step: 32
batch_size: 2048
buffer_capacity: 1000000
warmup_steps: 16384
learning_starts: 16384
n_step: 3
algo:
  n_critics: 2
  critic_hidden: [256, 256]
  actor_lr: 6.0e-4
  critic_lr: 6.0e-4
  alpha_lr: 6.0e-4
  n_dropped_per_critic: 2
  critic_layer_norm: true
eval_every: 200000
checkpoint_every: 1000000
