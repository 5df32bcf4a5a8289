"""The PyBullet scene: world (one client), arm (IK), camera (render, in-view test), scene."""
