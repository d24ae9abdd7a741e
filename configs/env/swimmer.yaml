# @package _global_
# Brax swimmer. Starting defaults, not yet tuned (the trainer issue's benchmark tunes them); d from the TQC paper where it has one
env:
  name: swimmer
  episode_length: 1000
  backend: generalized   # Brax implements the swimmer on generalized only
  reset: pool   # an ended env restarts from a random one of the num_envs initial states drawn at start: no reset in the compiled step (envs/wrappers.py; "fresh" draws anew)
  action_repeat: 1
total_env_steps: 5000000
num_envs: 1024
unroll_length: 8
updates_per_step: 1.0
batch_size: 8192
buffer_capacity: 1000000
warmup_steps: 32768
learning_starts: 32768
algo:
  n_dropped_per_critic: 2
eval_every: 200000
checkpoint_every: 1000000
