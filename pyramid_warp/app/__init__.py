"""The command's jobs: the frame loop, progress, the report and ``inspect``."""
