"""The same collider paths on the CPU and on CUDA agree within 1e-4 of the scene diagonal."""

import numpy as np
import pytest
from cross_device import CASES, cpu_result, crossing_depth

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
    check_crossing_agreement(cpu, cuda)


def check_crossing_agreement(cpu, other):
    """Every frame of ``other`` is outside every collider, as the CPU's is, and as close to the
    CPU's as a 1e-7 nudge of the input moves the CPU's own (the ball catches vertices on a knife
    edge from the frame it crosses the sheet); before the crossing, within 1e-4 of the diagonal."""
    sheet = cpu["sheet"]
    diagonal = float(np.linalg.norm(sheet.max(0) - sheet.min(0)))
    spread = np.abs(cpu["nudged"] - cpu["outputs"][None]).max(axis=(0, 2, 3))
    assert spread[:2].max() <= 1e-4 * diagonal  # well posed until the ball crosses
    for f, (a, b) in enumerate(zip(cpu["outputs"], other["outputs"])):
        assert np.abs(a - b).max() <= 1e-4 * diagonal + 2.0 * spread[f], f"frame {f}"
        for points in (a, b):
            assert crossing_depth(points, f).max() <= 1e-3 * diagonal, f"frame {f} penetrates"


def test_the_crossing_agreement_check_rejects_a_frame_that_misses_the_moved_colliders():
    # The check the CUDA run must pass, on the CPU: a nudged CPU run passes it against the other
    # three, and a run whose frame 3 never met the colliders' new poses (the previous output kept)
    # fails it.
    cpu = cpu_result("collision/continuous-crossing")
    nudged = {"outputs": cpu["nudged"][0]}
    check_crossing_agreement({**cpu, "nudged": cpu["nudged"][1:]}, nudged)
    stale = cpu["outputs"].copy()
    stale[3] = stale[2]
    with pytest.raises(AssertionError, match="frame 3"):
        check_crossing_agreement(cpu, {"outputs": stale})
