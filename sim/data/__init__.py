"""Datasets on disk: the LeRobot v3.0 layout, written and read with pyarrow + numpy."""
