"""Every number of the paper (Korbach et al.) in one place: its tables and its settings.

The config's defaults (the ``paper`` preset) take the settings from here, and the study and the
report take the tables from here, so a number of the paper is spelled once. The sources are the
paper and its released code, as summarised in ``shared/reference/original-implementation.md``.
This module imports nothing from nbv.
"""

from __future__ import annotations

from typing import NamedTuple

#: The paper's names of its three classifiers, by our model key.
MODEL_LABELS = {"objects": "M(S_objects)", "robot": "M(S_robot)", "robot_pre": "M_pre(S_robot)"}

#: Table I: test accuracy % (rows: model, columns: test set).
ACCURACY = {
    "objects": {"objects": 68.39, "robot": 6.22},
    "robot": {"objects": 27.94, "robot": 31.33},
    "robot_pre": {"objects": 21.28, "robot": 55.11},
}

#: Table III: agent 5 (robot mode, M_pre(S_robot), 10 steps), true-class confidence, mean over
#: objects; steps to best is 77 / 18.
EVAL = {
    "start": 0.53,
    "first": 0.64,
    "first_change": 0.11,
    "best": 0.72,
    "best_change": 0.19,
    "steps_to_best": 4.28,
}
#: Accuracy % at agent 5's best pose (chosen with the label) and of single random views.
ACCURACY_BEST_POSE = 96.33
ACCURACY_SINGLE_VIEW = 55.11


class ClassifierTraining(NamedTuple):
    """BasicNet's training in the released code."""

    epochs: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    lr_step_epochs: int = 30
    lr_gamma: float = 0.1
    rotation_deg: float = 45.0


class Sac(NamedTuple):
    """Soft Actor-Critic: the paper's appendix and the released code's config."""

    total_steps: int = 900_000
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    lr: float = 3e-4
    buffer_size: int = 1_000_000
    learning_starts_per_class: int = 1000
    train_freq: int = 1
    gradient_steps: int = 1
    target_update_interval: int = 1
    net_arch: tuple[int, ...] = (64, 64)
    val_every_steps: int = 18_000
    val_episodes_per_object: int = 5
    val_steps: int = 10


CLASSIFIER = ClassifierTraining()
SAC = Sac()
#: Poses per class of each image set, and evaluation start poses per object.
POSES_PER_CLASS = 2000
EVAL_EPISODES_PER_OBJECT = 1000
