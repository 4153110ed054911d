"""File formats on disk: TUM trajectories, case folders, result folders."""
