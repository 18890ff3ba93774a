"""CPU results for the CPU-vs-CUDA agreement tests.

The GPU machine's Warp build has no CPU compiler, so a CUDA test cannot always run its CPU twin in
the same process.  Each case here is a function ``device -> dict of arrays``; a test calls
:func:`cpu_result`, which runs the case on the CPU when Warp can compile for it, and otherwise reads
the arrays recorded on a CPU machine by

    python tests/cross_device.py cpu_results.npz

from the file named by ``PYRAMID_WARP_CPU_RESULTS`` (the test skips when neither is possible).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
import meshes  # noqa: E402

import pyramid_warp as pw  # noqa: E402

CASES = {}

SOLVER_CONFIGS = {
    "chebyshev-scale-safe": dict(iterations=60, solver="chebyshev", rho=0.95, height_mode="scale_safe"),
    "jacobi-absolute-stiffness": dict(iterations=60, solver="jacobi", height_mode="absolute", stiffness=0.3),
    "edge-strain": dict(iterations=40, solver="chebyshev", rho=0.95, edge_strain_weight=2.0),
    "volume": dict(iterations=40, volume_weight=1.0, rho=0.95),
    "dynamics": dict(iterations=30, dynamics=True, time_step=1.0 / 24.0, rho=0.95),
    "dynamics-substeps-follow": dict(iterations=30, dynamics=True, time_step=1.0 / 24.0, rho=0.95, dynamics_substeps=3,
                                     follow=0.3, gravity=9.81),
}


def solver_case_input():
    mesh = meshes.quad_sphere(8)
    pose = mesh[0] * np.array([1.2, 0.9, 1.0]) + np.random.default_rng(0).normal(scale=0.02, size=mesh[0].shape)
    return mesh, pose


def _solver_case(config):
    def run(device):
        (points, counts, indices), pose = solver_case_input()
        d = pw.Deformer(points, counts, indices, device=device, config=meshes.pyramid_config(**config))
        first = d.solve(pose)
        second = d.solve(pose * 1.01)  # a second frame: dynamics carries state, graphs replay
        return {"first": first, "second": second, "iterations": np.array(d.stats.iterations)}

    return run


for _name, _config in SOLVER_CONFIGS.items():
    CASES[f"solver/{_name}"] = _solver_case(_config)


def collision_case(device):
    """Both collision passes through the Deformer: a sheet pushed by a descending icosphere and
    swept by a capsule that crosses it fast, with friction on the capsule (6 frames)."""
    from collision_scenes import grid_sheet, icosphere

    from pyramid_warp.collision import CapsuleCollider, CollisionPipeline, MeshCollider

    sheet, counts, indices = grid_sheet(25, 2.0)
    vertices, faces = icosphere(0.4, 3)
    colliders = [
        MeshCollider(faces, lambda t: vertices + [0.3, 0.0, 0.55 - 0.1 * t], thickness=0.02),
        CapsuleCollider(lambda t: [[-0.6, -1.2 + 0.5 * t, -0.3 + 0.05 * t], [-0.6, -1.2 + 0.5 * t, 0.3 + 0.05 * t]],
                        0.15, thickness=0.01, friction_static=0.3, friction_kinetic=0.2),
    ]
    deformer = pw.Deformer(sheet, counts, indices, config=meshes.pyramid_config(iterations=20), device=device)
    pipeline = CollisionPipeline(colliders, deformer.num_solver_points, device=device)
    previous, outputs, resolved = None, [], []
    for f in range(6):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        out = deformer.solve(pipeline.resolve_input(previous, sheet), contacts=pipeline)
        previous = out
        outputs.append(out)
        resolved.append(pipeline.frame_report()["pass1_resolved"])
    return {"sheet": sheet, "outputs": np.stack(outputs), "pass1_resolved": np.array(resolved)}


CASES["collision/sheet-sphere-capsule"] = collision_case


# The crossing scene's colliders at time t (frame f is solved at t = f), off the sheet's 0.1 grid:
# a vertex on the capsule's axis or in the plane of a cube face is a tie (either side is right), and
# rounding would decide it differently on the CPU and on CUDA.
CROSSING_BALL_RADIUS, CROSSING_CUBE_HALF, CROSSING_CAPSULE_RADIUS = 0.3, 0.25, 0.12


def crossing_shapes():
    """The ball's icosphere and the cube, each as (vertices, faces) about its centre."""
    from collision_scenes import box, icosphere

    return icosphere(CROSSING_BALL_RADIUS, 2), box([-CROSSING_CUBE_HALF] * 3, [CROSSING_CUBE_HALF] * 3)


def crossing_ball_transform(t):
    """The ball turns 90 degrees a frame and crosses the sheet upward between frames 0 and 1."""
    from collision_scenes import rotation_z_matrix

    m = rotation_z_matrix(0.5 * np.pi * t)
    m[3, :3] = [-0.387, -0.287, -1.5 if t < 1 else 0.3 + 0.02 * t]
    return m


def crossing_cube_at(t):
    return np.array([0.437, 0.313, 1.5 if t < 1 else -0.28 - 0.02 * t])


def crossing_capsule_at(t):
    return np.array([[-0.613 + 0.05 * t, 0.587, -0.3], [-0.613 + 0.05 * t, 0.587, 0.3]])


def crossing_depth(points, t):
    """How deep each point is inside any of the crossing scene's colliders at time ``t`` (positive
    inside; the ball's icosphere and the cube by their face planes, the capsule exactly)."""
    from collision_scenes import capsule_depth, convex_depth

    (ball_v, ball_f), (cube_v, cube_f) = crossing_shapes()
    ball = crossing_ball_transform(t)
    a, b = crossing_capsule_at(t)
    return np.max([convex_depth(points, ball_v @ ball[:3, :3] + ball[3, :3], ball_f),
                   convex_depth(points, cube_v + crossing_cube_at(t), cube_f),
                   capsule_depth(points, a, b, CROSSING_CAPSULE_RADIUS)], axis=0)


def crossing_outputs(device, nudge: float = 0.0, seed: int = 0):
    """The six solved frames of the crossing scene (``nudge``: the input moved by that share of
    the diagonal, randomly from ``seed``, as round-off would), and the automatic rho."""
    from collision_scenes import grid_sheet

    from pyramid_warp.collision import CapsuleCollider, CollisionPipeline, MeshCollider

    sheet, counts, indices = grid_sheet(21, 2.0)
    (ball_v, ball_f), (cube_v, cube_f) = crossing_shapes()
    colliders = [
        MeshCollider(ball_f, ball_v, transform=crossing_ball_transform, thickness=0.02, friction_static=5.0,
                     friction_kinetic=5.0),
        MeshCollider(cube_f, lambda t: cube_v + crossing_cube_at(t), thickness=0.02),
        CapsuleCollider(crossing_capsule_at, CROSSING_CAPSULE_RADIUS, thickness=0.01),
    ]
    pose = sheet + nudge * meshes.diagonal(sheet) * np.random.default_rng(seed).standard_normal(sheet.shape) * [1, 1, 0]
    deformer = pw.Deformer(sheet, counts, indices, config=pw.SolverConfig(iterations=20), device=device)
    pipeline = CollisionPipeline(colliders, deformer.num_solver_points, device=device)
    previous, outputs = None, []
    for f in range(6):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        solve_input = previous if f == 3 else pipeline.resolve_input(previous, pose)
        previous = deformer.solve(solve_input, contacts=pipeline)
        outputs.append(previous)
        pipeline.frame_report()
    return sheet, np.stack(outputs), deformer.stats.rho


def continuous_collision_case(device):
    """Continuous pass 1 and pass 2 through the Deformer (its loop replayed from a graph on CUDA):
    a rigid icosphere crossing the sheet in one frame while turning 90 degrees a frame, a cube moved
    by its points crossing the other way, and a capsule; frame 3 skips pass 1 while all of them
    move (the solve starts from the last output), so pass 2 must see the new poses.  Also the same
    shot with the input nudged by 1e-7 of the diagonal, four times: how far round-off alone moves
    it (where a vertex is caught by the crossing ball is decided on a knife edge)."""
    sheet, outputs, rho = crossing_outputs(device)
    nudged = np.stack([crossing_outputs(device, 1e-7, seed)[1] for seed in range(1, 5)])
    return {"sheet": sheet, "outputs": outputs, "rho": np.array(rho), "nudged": nudged}


CASES["collision/continuous-crossing"] = continuous_collision_case


def capture_case(kind: str):
    """Frictionless capture through the solve (test_collision_capture): a collider crossing the
    sheet in frame 1, then holding still; pass 2 replayed from the solver's graph on CUDA."""

    def run(device):
        from test_collision_capture import HOLD, center_path, make_collider, skin_mesh, solve_frames

        from pyramid_warp.collision import CollisionPipeline

        skin, counts, indices = skin_mesh("sheet")
        _, center = center_path("sheet", 1)
        collider, _ = make_collider(kind, center, friction=0.0)
        pipeline = CollisionPipeline([collider], len(skin), device=device, substeps=4)
        outputs = solve_frames(pipeline, pw.Deformer(skin, counts, indices, device=device), skin, 2 + HOLD)
        return {"outputs": np.stack(outputs)}

    return run


for _kind in ("sphere", "mesh_points"):
    CASES[f"collision/capture-{_kind}"] = capture_case(_kind)


def bending_defaults_case(device):
    """The default constraint set with bending, float64, on an icosphere whose upper half turned
    (test_bending); solved twice so that CUDA replays its captured graph."""
    from test_bending import rotation

    points, counts, indices = meshes.icosphere(3)
    upper = np.clip(points[:, 2] * 2.0, 0.0, 1.0)[:, None]  # the upper half turned, blended
    pose = (1.0 - upper) * points + upper * (points @ rotation([1, 0, 0], 0.6).T)
    d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(precision="float64", rho=0.9), device=device)
    assert d.solver.uses_bending
    return {"points": points, "first": d.solve(pose), "second": d.solve(pose)}


CASES["bending/defaults-turned-icosphere"] = bending_defaults_case


def cpu_jit_available() -> bool:
    from warp._src import context

    wp.init()
    return context.runtime.llvm is not None


def cpu_result(name: str) -> dict:
    """The CPU arrays of case ``name``: computed here if possible, else recorded (see module doc)."""
    import pytest

    if cpu_jit_available():
        return CASES[name]("cpu")
    path = os.environ.get("PYRAMID_WARP_CPU_RESULTS")
    if not path:
        pytest.skip("Warp has no CPU compiler here and PYRAMID_WARP_CPU_RESULTS names no recorded CPU results")
    with np.load(path) as data:
        keys = [k for k in data.files if k.startswith(name + ":")]
        if not keys:
            pytest.skip(f"{path} has no recorded results for {name}")
        return {k.split(":", 1)[1]: data[k] for k in keys}


def main(path: str) -> None:
    wp.config.log_level = wp.LOG_WARNING
    arrays = {}
    for name, run in CASES.items():
        for key, value in run("cpu").items():
            arrays[f"{name}:{key}"] = np.asarray(value)
    np.savez(path, **arrays)
    print(f"wrote {len(CASES)} cases to {path}")


if __name__ == "__main__":
    main(sys.argv[1])
