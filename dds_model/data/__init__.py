"""Data on disk: capture folders, checkpoints, the real NYU frame, and simulate (scenes rendered into capture
folders)."""
