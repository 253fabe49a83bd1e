"""Simulation: the two worlds (bridge/, nav/), their robots, the contracts (numpy + mujoco; never torch).

Importing this package chooses MuJoCo's OpenGL backend before mujoco is first imported (see gl.py) and
registers every env id with gymnasium (registry.py); nothing heavier: no mujoco, no renderer.
"""

from onevla.sim.gl import choose_backend

choose_backend()

from onevla.sim.registry import register_envs  # noqa: E402  (after the backend choice, as mujoco reads it once)

register_envs()
