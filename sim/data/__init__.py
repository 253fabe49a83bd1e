"""Datasets on disk: the LeRobot v3.0 layout (DESIGN.md 3.5), written and read with pyarrow + numpy."""
