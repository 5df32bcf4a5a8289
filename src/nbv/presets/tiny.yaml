# For tests: 3 classes, 48 px, a few poses and steps. Numbers from it mean little, but its
# classifiers are above chance and their outputs depend on the view, so policies differ and the
# end-to-end tests can catch a metric bug: the hand view (as quick) shows the object, not the
# room. With the full frame and 6 epochs every classifier of a tiny study tested at 33.3 %
# (chance); M(S_objects)'s best validation accuracy over seeds 0, 1, 2 with the hand view was
# 58 / 50 / 67 % after 6 epochs and 75 / 50 / 83 % after 10 (12 validation images).
name: tiny
scene:
  objects:
    count: 3
  camera:
    size_px: 48
    view: hand
    window_m: 0.25
dataset:
  poses: 40
  chunk_size: 16
  workers: 1
classifier:
  width: 0.5
  epochs: 10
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
