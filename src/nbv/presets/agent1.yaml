# Paper agent 1: M(S_objects), robot mode, 100 steps per episode.
name: agent1
scene: {mode: robot}
env: {classifier: objects, steps_per_episode: 100}
