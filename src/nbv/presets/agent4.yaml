# Paper agent 4: M(S_objects), object-only mode, 10 steps per episode.
name: agent4
scene: {mode: objects}
env: {classifier: objects, steps_per_episode: 10}
