# A run folder's config.yaml as nbv wrote it for the tiny preset at commit 10c9c1c (2026-12-18),
# before config.ADDED_KEYS existed: tests/test_config.py opens it with today's code.
name: tiny
seed: 0
scene:
  mode: robot
  objects:
    set: objects
    count: 3
    frame: original
    mesh_scale: 1.0
    colour_rgba:
    - 0.8
    - 0.8
    - 0.8
    - 1.0
  arm:
    model: j2s7s300
    ee_link: ''
    ik_outer_iterations: 10
    ik_inner_iterations: 100
    ik_residual_m: 1.0e-05
    ik_restarts: 3
    position_tolerance_m: 0.001
    orientation_tolerance_deg: 0.5
  camera:
    eye_m:
    - 0.0
    - 0.27
    - 0.55
    direction:
    - 1.0
    - 0.0
    - 0.0
    up:
    - 0.0
    - 0.0
    - 1.0
    fov_deg: 54.43
    focal_px: 0.0
    size_px: 48
    near_m: 0.01
    far_m: 2.0
    view: full
    window_m: 0.25
  box_min_m:
  - 0.4
  - -0.05
  - -0.05
  box_max_m:
  - 0.8
  - 0.05
  - 0.05
  rotation_sampler: uniform
dataset:
  poses: 40
  split:
  - 0.8
  - 0.1
  - 0.1
  sets:
  - objects
  - robot
  workers: 1
  chunk_size: 16
  min_visible_fraction: 0.0
  max_resample: 50
classifier:
  head: paper
  width: 0.5
  epochs: 6
  batch_size: 8
  lr: 0.001
  weight_decay: 0.0001
  lr_step_epochs: 30
  lr_gamma: 0.1
  rotation_deg: 45.0
  hflip: false
  patience: 0
  finetune_epochs: 0
  bf16: false
  inference: fp32
  device: auto
  threads: 1
env:
  classifier: objects
  steps_per_episode: 5
  observation: paper
  fuse_probabilities: false
  step_features: false
  unreachable: refuse
  reward: cdiff
  action_mode: absolute
  delta_position_m: 0.05
  delta_rotation_deg: 45.0
  reward_scale: 10.0
  first_step_reward: zero
  out_of_view_penalty: -10.0
  unreachable_penalty: -10.0
  object_order: ascending
  confidence_threshold: 0.0
  visible_fraction: false
  step_ik_restarts: 0
agent:
  total_steps: 60
  batch_size: 16
  tau: 0.005
  gamma: 0.99
  lr: 0.0003
  buffer_size: 1000
  learning_starts: 20
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1
  ent_coef: auto
  target_entropy: auto
  net_arch:
  - 16
  n_envs: 1
  vec_env: auto
  init_from: ''
  val_every_steps: 30
  val_episodes_per_object: 1
  val_steps: 3
  checkpoint_every_steps: 30
  device: auto
eval:
  episodes_per_object: 2
  steps: 3
  policies:
  - agent
  - start_only
  - random
  - sweep
  - greedy
  - oracle
  greedy_candidates: 2
reproduce:
  agents:
  - agent4
  - agent4-deployable
