# The README's main job: the whole study at reduced scale on a 2-core laptop (budget ~20 min).
# Labelled "quick" in every output: fewer poses, 64 px images, a half-width BasicNet, short
# training, and few evaluation episodes. See docs/ for the accuracy-vs-resolution table behind it.
name: quick
scene:
  camera:
    size_px: 64
dataset:
  poses: 200
  chunk_size: 512
classifier:
  width: 0.5
  epochs: 25
  batch_size: 64
  lr_step_epochs: 10
  patience: 8
  finetune_epochs: 15
agent:
  total_steps: 12000
  learning_starts: 1000
  buffer_size: 50000
  val_every_steps: 2000
  val_episodes_per_object: 2
  checkpoint_every_steps: 2000
eval:
  episodes_per_object: 10
