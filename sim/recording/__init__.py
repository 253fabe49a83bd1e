"""Recording demonstrations into LeRobot datasets (generate.py) and replaying them in the sim (replay.py)."""
