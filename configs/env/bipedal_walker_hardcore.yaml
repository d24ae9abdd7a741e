# @package _global_
# gymnasium BipedalWalkerHardcore-v3 (Box2D, CPU). Both variants share ONE set of
# hyper-parameters (as the source did), algo=tqc_plus, which this preset selects (algo=... on the command line
# still picks another); the keys here are the loop's, not the algorithm's.
defaults:
  - override /algo: tqc_plus
env:
  name: bipedal_walker_hardcore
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
# 3-step returns: with the paper's networks on the GPU (5 seeds, BENCHMARKS.md session 37) the easy walker's first
# episode >= 300 came at episodes 46-65 (median 53; 15-24k env steps), against 66-105 (median 100; 19-29k) with
# n_step 1 (a run of 2026-12-13 on the older tree 1fb2885); by that run's budget (48k env steps) neither had solved,
# and the best last-10 means' median was 248 against 197. The CPU probes' small critics agreed (sessions 17-18).
# Measured on the easy walker only; Hardcore shares the one set. n_step=1 gives the one-step target back
n_step: 3
