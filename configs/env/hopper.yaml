# @package _global_
# Brax hopper, tuned lightly: preset B of benchmarks/trainer_vs_brax.py (Brax's SAC loop with N = 2 critics
# 2x256, lr 6e-4), the only preset run on hopper (H200, 2026-12-13, 1 seed: 1079 at 56 s, best 1263; Brax SAC
# reached 975 at 73 s; BENCHMARKS.md). d = 5 per critic as the paper's hopper.
env:
  name: hopper
  episode_length: 1000
  backend: positional
  reset: pool   # an ended env restarts from a random one of the num_envs initial states drawn at start: no reset in the compiled step (envs/wrappers.py; "fresh" draws anew)
  action_repeat: 1
total_env_steps: 5000000
num_envs: 128
unroll_length: 1
updates_per_step: 64
batch_size: 512
buffer_capacity: 1000000
warmup_steps: 8192
learning_starts: 8192
algo:
  n_critics: 2
  critic_hidden: [256, 256]
  actor_lr: 6.0e-4
  critic_lr: 6.0e-4
  alpha_lr: 6.0e-4
  n_dropped_per_critic: 5
eval_every: 200000
checkpoint_every: 1000000
