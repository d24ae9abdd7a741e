# @package _global_
# Pendulum-v1 on the host loop (env=gym env.id=Pendulum-v1 with a name of its own): the quick check of issue 4
env:
  name: pendulum_v1
  vectorization: sync     # sync | async (one process per env)
  episode_length: null    # null keeps the id's own time limit
  fall_reward: null        # a number: the reward stored for a fall (a terminating -100); returns stay the env's
  action_repeat: 1         # each action held for k simulator steps, rewards summed (a frame skip); counts stay agent steps
num_envs: 1
total_env_steps: 20000
warmup_steps: 1000
learning_starts: null     # as soon as the buffer holds one batch
normalize_obs: false
eval_every: 2000
eval_envs: 4
checkpoint_every: 10000
