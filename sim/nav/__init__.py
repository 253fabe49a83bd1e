"""Navigation: houses, the differential-drive base, episodes, language, the expert, metrics, the envs."""
