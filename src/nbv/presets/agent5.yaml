# Paper agent 5: M_pre(S_robot), robot mode, 10 steps per episode, initialised from agent 4.
name: agent5
scene: {mode: robot}
env: {classifier: robot_pre, steps_per_episode: 10}
agent: {init_from: agent4}
