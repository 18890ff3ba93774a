"""The device a call runs on when it names none."""

from __future__ import annotations

import warp as wp


def default_device() -> str:
    """The first CUDA device when Warp sees one, else the CPU: what the command's ``--device``,
    ``deform_stage`` and the bind's steps called alone (``compute_pyramid_coordinates``,
    ``enclosed_volume``) run on when no device is named."""
    return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
