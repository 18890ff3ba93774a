"""Shared test set-up: quiet Warp, and the CUDA marker skipping where no GPU is present."""

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING


def pytest_collection_modifyitems(config, items):
    if wp.is_cuda_available():
        return
    skip = pytest.mark.skip(reason="no CUDA device on this machine")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)
