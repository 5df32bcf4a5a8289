# Paper agent 3: M(S_objects), object-only mode, 100 steps per episode.
name: agent3
scene: {mode: objects}
env: {classifier: objects, steps_per_episode: 100}
