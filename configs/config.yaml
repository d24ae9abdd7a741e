# python -m tqc_jax.run env=ant algo=tqc num_envs=... ; every key below can be overridden on the command line
defaults:          # later entries win: an env's preset overrides the algorithm's and these defaults
  - _self_
  - algo: tqc
  - env: pendulum
  - override hydra/job_logging: stdout   # no log file in the working directory

seed: 0
run_dir: null            # default: runs/<env>_<algo>_s<seed>_<date-time> (_2, _3, ... where taken)
resume: null             # a run directory: continue its latest checkpoint
eval_every: 10000        # env steps
eval_envs: 16
eval_device: null         # on-device trainer: cpu evaluates on the host's CPU in a thread beside training (null: in line, on the training device)
eval_shards: auto         # with eval_device=cpu: the eval envs in this many equal shards, one thread each (auto: up to half the cores, >= 8 envs a shard)
checkpoint_every: 50000  # env steps; also at the end
checkpoint_buffer: true  # false: checkpoints leave the replay buffer out (smaller; a resume then refills it)
keep_checkpoints: null   # K: only the newest K checkpoints stay (one with a 1M humanoid buffer is ~2 GB); null: all
resume_refill_steps: null  # a resume without the buffer collects this many env steps before updating (null: as many as the buffer held, at most buffer_capacity)
progress: true
compilation_cache: ~/.cache/tqc_jax/xla  # compiled programs kept across runs (seed sweeps, resumes); null: off

total_env_steps: 100000
num_envs: 128
unroll_length: 1
updates_per_step: 1.0
batch_size: 256
buffer_capacity: 1000000
warmup_steps: 10000
learning_starts: 10000
normalize_obs: true
reward_scale: 1.0
scan_unroll: auto         # the update scan's unroll (auto: 4 on GPU/TPU, where it was measured faster; 1 on the CPU)
n_step: 1                 # n-step returns, both loops (1: the paper's one-step target)
split_iteration: false    # on-device only: the iteration as two programs (env steps; updates) compiled in parallel
# host loop only (gymnasium envs: env=gym env.id=..., env=bipedal_walker, ...); on-device envs refuse other values
utd: 1.0                  # gradient updates per stored transition
train_freq: 1             # vector steps between update calls, each doing all their updates (SB3's train_freq)
batch_size_start: null    # TQC+: grow the batch from this size to batch_size ...
batch_growth_updates: 0   # ... over this many updates ...
batch_size_steps: 4       # ... in this many geometric sizes (one compiled update program each)
max_episodes: null        # stop after this many training episodes (the last vector step finished: up to num_envs - 1 more)
solved_return: null       # stop once the mean of the last 10 training episode returns reaches this
num_seeds: 1              # lanes: seeds seed..seed+num_seeds-1 trained at once, vmapped in one process
                          # (total_env_steps, warmup_steps, learning_starts then count each lane's env steps)
lane_hparams: null        # lanes' own settings, one value per lane: {gamma: [0.99, 0.98], critic_lr: [3e-4, 7e-4]}
pin_thread: auto          # the loop's Python thread on its own core (auto: on GPU/TPU with >= 2 cores); true / false
host_scan_steps: auto     # K > 0: K vector steps per jitted call, each env step called back from the program;
                          # 0: one call per step; auto: 100 on GPU/TPU at one env, one lane and train_freq 1, else 0

hydra:
  run:
    dir: .
  sweep:                  # -m: the sweep's record (multirun.yaml) under runs/, no empty per-job folders; each job
    dir: runs/multirun_${now:%Y%m%d-%H%M%S}   # writes to its own run_dir
    subdir: .
  output_subdir: null
  job:
    chdir: false
