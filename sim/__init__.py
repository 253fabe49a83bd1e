"""Simulation: scenes, robots, tasks, experts and the contracts (numpy + mujoco; never torch).

Importing this package chooses MuJoCo's OpenGL backend before mujoco is first imported (see gl.py), and
nothing heavier.
"""

from onevla.sim.gl import choose_backend

choose_backend()
