# TQC (Kuznetsov et al., 2020): the paper's settings
name: tqc
n_critics: 5
n_quantiles: 25
n_dropped_per_critic: 2
critic_hidden: [512, 512, 512]
actor_hidden: [256, 256]
critic_layer_norm: false
critic_dropout: 0.0  # DroQ's dropout in the critics (0.01 there; Dense -> Dropout -> LayerNorm -> ReLU)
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
policy_delay: 1  # the actor and temperature step in every policy_delay-th update (TD3; SBX policy_delay)
