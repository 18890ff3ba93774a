"""The devices a test runs on: the CPU everywhere and ``cuda:0`` where a GPU is present (conftest
skips the ``cuda``-marked case elsewhere)."""

import pytest

#: Parametrize a test taking ``device`` over the CPU and the first CUDA device.
ON_EVERY_DEVICE = pytest.mark.parametrize("device", ["cpu", pytest.param("cuda:0", marks=pytest.mark.cuda)])
