# For tests: 3 classes, 48 px, a few poses and steps. Numbers from it mean nothing, but its
# classifier's outputs depend on the view (at 32 px and 20 poses they did not), so policies differ.
name: tiny
scene:
  objects:
    count: 3
  camera:
    size_px: 48
dataset:
  poses: 40
  chunk_size: 16
  workers: 1
classifier:
  width: 0.5
  epochs: 6
  batch_size: 8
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
  agents: [agent4, agent4-deployable]
