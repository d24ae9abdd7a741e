# @package _global_
# Brax humanoid: ant's tuned loop (preset C of benchmarks/trainer_vs_brax.py), not searched for humanoid. On one
# H200 (2026-12-13, seed 0, fresh resets) it reached 3,600 at 77 s from start and 7,933 at 542 s, with eval
# returns that swing. On one H100 with the pool reset: 3,600 at 68-79 s with a cold compile, and at 40.0, 47.7 and
# 48.6 s (seeds 1, 3, 4) with a warm compilation cache (BENCHMARKS.md, session 9). d = 2 as the paper's humanoid.
env:
  name: humanoid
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
algo:
  n_critics: 2
  critic_hidden: [256, 256]
  actor_lr: 6.0e-4
  critic_lr: 6.0e-4
  alpha_lr: 6.0e-4
  n_dropped_per_critic: 2
eval_every: 200000
checkpoint_every: 1000000
