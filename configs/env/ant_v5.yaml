# @package _global_
# gymnasium Ant-v5 (MuJoCo, CPU), the TQC paper's setup: 1 env, UTD 1, batch 256, d=2 of 25 per critic, 10k random steps
# (UTD 1, batch 256 and the 10k random steps are config.yaml's defaults, not set here, so that an algo preset's
# own win: algo=droq runs its utd 20 and 5,000 random steps, algo=tqc_plus its utd 4 and batch schedule)
env:
  name: ant_v5
  vectorization: sync
  episode_length: null
  fall_reward: null        # a number: the reward stored for a fall (a terminating -100); returns stay the env's
  action_repeat: 1         # each action held for k simulator steps, rewards summed (a frame skip); counts stay agent steps
num_envs: 1
total_env_steps: 1000000
normalize_obs: false
buffer_capacity: 1000000
algo:
  n_dropped_per_critic: 2
eval_every: 10000
eval_envs: 10
checkpoint_every: 50000
