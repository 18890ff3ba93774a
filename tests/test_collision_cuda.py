"""The same collider paths on the CPU and on CUDA agree within 1e-4 of the scene diagonal."""

import numpy as np
import pytest

import pyramid_warp as pw
from collision_scenes import grid_sheet, icosphere
from pyramid_warp.collision import CapsuleCollider, CollisionPipeline, MeshCollider


def run(device):
    """Both passes through the Deformer: a sheet pushed by a descending icosphere and swept by a
    capsule that crosses it fast, with friction on the capsule."""
    sheet, counts, indices = grid_sheet(25, 2.0)
    vertices, faces = icosphere(0.4, 3)
    colliders = [
        MeshCollider(faces, lambda t: vertices + [0.3, 0.0, 0.55 - 0.1 * t], thickness=0.02),
        CapsuleCollider(lambda t: [[-0.6, -1.2 + 0.5 * t, -0.3 + 0.05 * t], [-0.6, -1.2 + 0.5 * t, 0.3 + 0.05 * t]],
                        0.15, thickness=0.01, friction_static=0.3, friction_kinetic=0.2),
    ]
    deformer = pw.Deformer(sheet, counts, indices, config=pw.SolverConfig(iterations=20), device=device)
    pipeline = CollisionPipeline(colliders, len(sheet), device=device)
    previous, outputs = None, []
    for f in range(6):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        out = deformer.solve(pipeline.resolve_input(previous, sheet), contacts=pipeline)
        previous = out
        outputs.append((out, pipeline.frame_report()))
    return sheet, outputs


@pytest.mark.cuda
def test_collisions_agree_between_cpu_and_cuda():
    sheet, cpu = run("cpu")
    _, cuda = run("cuda:0")
    diagonal = float(np.linalg.norm(sheet.max(0) - sheet.min(0)))
    for f, ((a, ra), (b, rb)) in enumerate(zip(cpu, cuda)):
        assert np.abs(a - b).max() <= 1e-4 * diagonal, f"frame {f}"
        assert abs(ra["pass1_resolved"] - rb["pass1_resolved"]) <= 2, f"frame {f}"
    assert cpu[-1][1]["pass1_resolved"] > 10
