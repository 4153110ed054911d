"""Tracking: the per-session loop that joins the geometric and the semantic rates."""
