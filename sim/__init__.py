"""Simulation: scenes, robots, tasks, experts and the contracts (numpy + mujoco; never torch).

Importing this package chooses MuJoCo's OpenGL backend before mujoco is first imported, and loads Triton
first where it is installed, so that a model can share the process with the renderer (see gl.py); nothing
heavier.
"""

from onevla.sim.gl import choose_backend, preload_triton

choose_backend()
preload_triton()
