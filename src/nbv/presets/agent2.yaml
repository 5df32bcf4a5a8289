# Paper agent 2: M_pre(S_robot), robot mode, 100 steps per episode.
name: agent2
scene: {mode: robot}
env: {classifier: robot_pre, steps_per_episode: 100}
