# For tests: 3 classes, 32 px, a few poses and steps. Numbers from it mean nothing.
name: tiny
scene:
  objects:
    count: 3
  camera:
    size_px: 32
dataset:
  poses: 20
  chunk_size: 16
  workers: 1
classifier:
  width: 0.25
  epochs: 2
  batch_size: 16
  bf16: false
env:
  steps_per_episode: 5
agent:
  total_steps: 60
  batch_size: 16
  learning_starts: 20
  buffer_size: 1000
  net_arch: [16]
  val_every_steps: 30
  val_episodes_per_object: 1
  val_steps: 3
  checkpoint_every_steps: 30
eval:
  episodes_per_object: 2
  steps: 3
  greedy_candidates: 2
reproduce:
  agents: [agent4]
