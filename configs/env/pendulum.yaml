# @package _global_
# the tiny pure-JAX swing-up: learns in a minute on a laptop CPU
env:
  name: pendulum
  episode_length: 200
  backend: null
  reset: fresh  # a new initial state at every reset ("pool": a random one of the num_envs drawn at start)
  action_repeat: 1
total_env_steps: 24000
num_envs: 16
unroll_length: 4
updates_per_step: 4.0
batch_size: 128
buffer_capacity: 50000
warmup_steps: 2000
learning_starts: 2000
algo:
  n_critics: 2
  critic_hidden: [64, 64]
  actor_hidden: [64, 64]
  actor_lr: 1.0e-3
  critic_lr: 1.0e-3
eval_every: 8000
checkpoint_every: 12800   # whole iterations of 64 env steps
