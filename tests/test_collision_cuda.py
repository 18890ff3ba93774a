"""The same collider paths on the CPU and on CUDA agree within 1e-4 of the scene diagonal."""

import numpy as np
import pytest
from cross_device import CASES, cpu_result

NAME = "collision/sheet-sphere-capsule"


@pytest.mark.cuda
def test_collisions_agree_between_cpu_and_cuda():
    cpu = cpu_result(NAME)
    cuda = CASES[NAME]("cuda:0")
    sheet = cpu["sheet"]
    diagonal = float(np.linalg.norm(sheet.max(0) - sheet.min(0)))
    for f, (a, b) in enumerate(zip(cpu["outputs"], cuda["outputs"])):
        assert np.abs(a - b).max() <= 1e-4 * diagonal, f"frame {f}"
    assert np.abs(cpu["pass1_resolved"] - cuda["pass1_resolved"]).max() <= 2
    assert cpu["pass1_resolved"][-1] > 10


@pytest.mark.cuda
def test_continuous_collisions_agree_between_cpu_and_cuda_with_a_frame_without_pass1():
    name = "collision/continuous-crossing"
    cpu = cpu_result(name)
    cuda = CASES[name]("cuda:0")
    # The automatic rho, probed on each device: round-off must not move it off its rung.
    assert float(cuda["rho"]) == float(cpu["rho"])
    sheet = cpu["sheet"]
    diagonal = float(np.linalg.norm(sheet.max(0) - sheet.min(0)))
    for f, (a, b) in enumerate(zip(cpu["outputs"], cuda["outputs"])):
        assert np.abs(a - b).max() <= 1e-4 * diagonal, f"frame {f}"
