"""Phantom patients and synthetic bronchoscopy videos with ground truth."""
