"""sim/robots."""
