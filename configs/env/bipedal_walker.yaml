# @package _global_
# gymnasium BipedalWalker-v3 (Box2D, CPU). Both variants share ONE set of
# hyper-parameters (as the source did), algo=tqc_plus, which this preset selects (algo=... on the command line
# still picks another); the keys here are the loop's, not the algorithm's.
defaults:
  - override /algo: tqc_plus
env:
  name: bipedal_walker
  vectorization: sync
  episode_length: null
  fall_reward: null        # a number: the reward stored for a fall (a terminating -100); returns stay the env's
  action_repeat: 1         # each action held for k simulator steps, rewards summed (a frame skip); counts stay agent steps
num_envs: 1
total_env_steps: 1000000
normalize_obs: false
buffer_capacity: 1000000
eval_every: 20000
eval_envs: 4
checkpoint_every: 20000
