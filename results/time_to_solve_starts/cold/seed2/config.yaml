env: cartpole
model: ceril
preset: best
seed: 2
seeds: []
total_steps: 720000
out: results/time_to_solve_starts/cold/seed2
resume: ''
updates_per_chunk: 10
eval_points: 20
eval_episodes: 20
eval_deterministic: true
tb_video_decisions: 50
devices: 0
init_encoder: ''
teacher: ''
cache: true
cache_dir: /tmp/ceril_jax_cache_olfyqitr
sim:
  substeps: 3
  height: 40
  width: 80
  crop:
  - 0.1
  - 0.9
  - 0.2
  - 0.8
  physics_index: []
  disturbance:
    rate: 0.0
    magnitude: 0.0
    target: ''
events:
  threshold_pos: 0.02
  threshold_neg: 0.02
  refractory: 0.0
  mismatch_sigma: 0.0
  threshold_noise: 0.0
  shot_noise_rate: 0.0
  leak_rate: 0.0
control:
  mode: fixed
  min_substeps: 1
  max_substeps: 0
  min_events: 50
net:
  channels:
  - 16
  - 32
  - 32
  kernels:
  - 8
  - 4
  - 3
  strides:
  - 4
  - 2
  - 1
  features: 128
  hidden:
  - 64
  - 64
  decay_init:
  - -1.0
  - 1.0
  padding: valid
  integrate: 1.0
  sparse_blocks: 16
  detach_encoder: null
  head_input: projection
  head_stack: 4
  critic_input: state
ppo:
  num_envs: 64
  num_steps: 32
  lr: 0.001
  encoder_lr: 0.006
  anneal_lr: true
  gamma: 0.98
  gae_lambda: 0.95
  epochs: 10
  proj_epochs: 1
  proj_fraction: 1.0
  proj_minibatch_size: 0
  warmup_updates: 0
  heads_gate: 0.0
  proj_sequence: 1
  minibatch_size: 512
  clip: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  proj_coef: 1.0
  teacher_coef: 1.0
  proj_normalize: true
  normalize_obs: false
  normalize_targets: false
  normalize_reward: false
  max_grad_norm: 0.5
  value_loss: mse
  normalize_advantages: true
  time_weighting: false
distributed:
  coordinator: ''
  num_processes: 0
  process_id: -1
provenance:
- version: 0.1.0
  commit: 9e67f677fa33c00e5598bdbec2239f8bbb35657c
  dirty: false
  cpu: AuthenticAMD / 26 / 2 / AMD EPYC
