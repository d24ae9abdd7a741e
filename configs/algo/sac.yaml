# SAC with clipped double-Q: the baseline
name: sac
n_critics: 2
critic_hidden: [256, 256]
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
compute_dtype: float32
policy_delay: 1  # the actor and temperature step in every policy_delay-th update (TD3; SBX policy_delay)
