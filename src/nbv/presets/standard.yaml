# The study at a scale whose results mean something, in about an hour and a half on a 2-core
# machine with `nbv reproduce --jobs 2` (docs/RESULTS.md has its time and numbers). Labelled
# "standard" in every output: the hand view as in quick, at 64 px; 1,600 poses per class (paper
# 2000; with 800 both classifiers stayed below the paper's numbers, with 1,600 both pass them:
# docs/CLASSIFIER.md), a half-width BasicNet for 10 epochs (M_pre 12; paper 200),
# 50k SAC steps per agent (paper 900k), 10 evaluation start poses per object (paper 1000).
# Unlike the paper, the agents are paid for what a view adds to the fused decision
# (env.reward: fused_gain; the label in the reward only) and their best model is picked by the
# fused decision's validation C_diff (agent.select_by: auto): with the paper's per-view reward
# the deployable robot-mode agent did not beat random views (the 2026-12-19 studies: git show
# 0fe9f6c:docs/RESULTS.md, "Agents that learn"). `--set env.reward=cdiff` gives the paper's reward at this scale.
# A robot-mode step to a pose the arm cannot reach takes it to the closest pose its IK finds
# instead of being refused (env.unreachable: closest; objects mode has no arm), chosen on
# validation by the search named before it ran (docs/SEARCH.md, "The standard preset as the
# headline runs it"); `--set env.unreachable=refuse` gives the paper's refusals.
name: standard
scene:
  camera:
    size_px: 64
    view: hand
    window_m: 0.25
dataset:
  poses: 1600
  chunk_size: 512
classifier:
  width: 0.5
  epochs: 10
  batch_size: 64
  lr_step_epochs: 5
  patience: 0  # no early stopping: the first epochs' validation accuracy is too noisy (docs/CLASSIFIER.md)
  # M_pre: 10 epochs at lr 1e-3, then 2 at 1e-4 (with the models' 5 + 1 it reached 50.28 % and
  # 42.92 % on seeds 3 and 0; this, 58.40 and 52.71: docs/CLASSIFIER.md)
  finetune_epochs: 12
  finetune_lr_step_epochs: 10
env:
  reward: fused_gain
  unreachable: closest
agent:
  total_steps: 50000
  learning_starts: 1000
  buffer_size: 100000
  val_every_steps: 5000
  val_episodes_per_object: 2
  checkpoint_every_steps: 5000
eval:
  episodes_per_object: 10
  greedy_candidates: 4
