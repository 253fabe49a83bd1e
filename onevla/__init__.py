"""OneVLA-Sim: one Vision-Language-Action model for navigation and manipulation, in MuJoCo.

The repository's top-level folders are installed as subpackages of this one (see pyproject.toml):
`sim/` is `onevla.sim`, `model/` is `onevla.model`, and so on. This file stays light.
"""

__version__ = "0.1.0"
