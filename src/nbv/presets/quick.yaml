# The README's main job: the whole study at reduced scale on a 2-core laptop (budget ~20 min).
# Labelled "quick" in every output: 400 poses per class (paper 2000), 48 px images (paper 224), a
# half-width BasicNet, 8 epochs (M_pre 10; paper 200), 8k SAC steps per agent (paper 900k), few
# evaluation episodes. docs/CLASSIFIER.md has the accuracy-vs-resolution-vs-time table behind the
# choice.
# The hand view: the camera renders only a 0.25 m window around the held object (docs/SCENE.md),
# so the 48 px image shows the object, not the room (the full frame gave it ~12 px).
name: quick
scene:
  camera:
    size_px: 48
    view: hand
    window_m: 0.25
dataset:
  poses: 400
  chunk_size: 512
classifier:
  width: 0.5
  epochs: 8
  batch_size: 64
  lr_step_epochs: 6  # 6 epochs at lr 1e-3, then 2 at 1e-4 (docs/CLASSIFIER.md, 2026-12-20)
  patience: 0  # no early stopping: the first epochs' validation accuracy is too noisy (docs/CLASSIFIER.md)
  # M_pre: 8 epochs at 1e-3, then 2 at 1e-4 (with 4 + 1 it reached 32.5 % on S_robot over three
  # seeds; this, 42.6 %: docs/CLASSIFIER.md)
  finetune_epochs: 10
  finetune_lr_step_epochs: 8
# The agents' env: chosen by issue 30's search at this preset (docs/SEARCH.md), on the validation starts only, over five search seeds (100-104):
# paid for what a view adds to the fused decision (fused_gain; the label in the reward only),
# observing the fused belief, the last step (refused? the time left) and which sides of the
# object were seen (view_memory), commanding a turn and shift relative to the current pose
# (delta). Validation fused C_diff +0.424 against +0.224 for the paper's env (cdiff reward,
# per-view probabilities, absolute poses). `--set env.reward=cdiff --set env.action_mode=absolute
# ...` gives the paper's.
env:
  reward: fused_gain
  fuse_probabilities: true
  step_features: true
  view_memory: true
  action_mode: delta
agent:
  total_steps: 8000
  learning_starts: 1000
  buffer_size: 50000
  val_every_steps: 2000
  val_episodes_per_object: 2
  checkpoint_every_steps: 2000
eval:
  episodes_per_object: 5
  greedy_candidates: 4
