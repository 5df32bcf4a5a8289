# rl-zoo3 hyperparameters for nbv/NextBestView-v0: the paper's SAC (Korbach et al., Table II).
# The env's own arguments go on the command line (--env-kwargs), not here: rl-zoo3 2.9 gives
# env_kwargs from this file to the training env only, and builds its evaluation env without
# them. docs/ENV.md has the command.
nbv/NextBestView-v0:
  n_timesteps: !!float 9e5
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 256
  buffer_size: 1000000
  learning_starts: 18000
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
