"""SAC agents (stable-baselines3): training, validation, checkpoints with the replay buffer."""
