# @package _global_
# DroQ (Hiraoka et al., ICLR 2022) on TQC, as SBX builds it: two TQC critics with dropout and LayerNorm
# (Dense -> Dropout -> LayerNorm -> ReLU, the target critic with its dropout too), 20 updates per transition
# (REDQ's UTD) and the actor and temperature stepped once per transition (policy_delay = utd), 5,000 random
# steps first (REDQ's and DroQ's start; an env preset that sets warmup_steps wins, e.g. env=gym's 1,000).
# For the host loop (gymnasium envs), whose key `utd` this sets; on device use algo.critic_dropout,
# algo.critic_layer_norm and algo.policy_delay with updates_per_step instead.
algo:
  name: tqc
  n_critics: 2
  n_quantiles: 25
  n_dropped_per_critic: 2
  critic_hidden: [256, 256]
  actor_hidden: [256, 256]
  critic_layer_norm: true
  critic_dropout: 0.01
  d2rl: false  # D2RL's dense inputs: hidden layers after the first also take the input (actor and critics)
  gamma: 0.99
  tau: 0.005
  actor_lr: 3.0e-4
  critic_lr: 3.0e-4
  alpha_lr: 3.0e-4
  init_alpha: 1.0
  autotune_alpha: true
  target_entropy: null
  huber_kappa: 1.0
  truncate_actor: false
  compute_dtype: float32
  policy_delay: 20
utd: 20.0
warmup_steps: 5000
learning_starts: 5000
