"""Viewing episodes in meshcat: the generic MuJoCo mapping (scene.py) and the navigation view (nav.py)."""
