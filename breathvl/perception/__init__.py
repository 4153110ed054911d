"""Perception: what a frame shows (relative depth, lumens, anatomical landmarks)."""
