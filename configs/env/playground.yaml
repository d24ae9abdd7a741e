# @package _global_
# MuJoCo Playground, DM Control Suite on MJX (pip install -e '.[playground]'); env.task=... picks the task
# (envs.dm_control_suite_tasks()). Starting defaults, not yet tuned: sizes after Playground's Brax SAC config for
# the suite (128 envs, batch 512, 8 updates per vector step, 8192 steps before learning); d from the TQC paper
env:
  name: playground
  task: CheetahRun
  episode_length: 1000   # our EpisodeWrapper truncates (bootstrapped); the Playground env itself never does
  backend: null          # MJX, impl='jax'
  reset: fresh  # many tasks draw their goal at reset: "pool" would train on num_envs goals only
  action_repeat: 1       # as Playground's DM Control configs (one step = ctrl_dt / sim_dt physics substeps)
total_env_steps: 5000000
num_envs: 128
unroll_length: 1
updates_per_step: 8.0
batch_size: 512
buffer_capacity: 1000000
warmup_steps: 8192
learning_starts: 8192
algo:
  n_dropped_per_critic: 2
eval_every: 100000
checkpoint_every: 1000000
