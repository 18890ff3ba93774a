"""The collision model is static: frames of moving colliders, with both passes, leave every array it
owns and every attribute it holds as built; what they pose lives in the per-frame state."""

import dataclasses

import meshes
import numpy as np
import pytest
import warp as wp
from collision_scenes import box, grid_sheet, icosphere, translation

import pyramid_warp as pw
from pyramid_warp.collision import CapsuleCollider, CollisionPipeline, MeshCollider


def snapshot(model):
    """Every field of ``model``: the identity of its value and, for each device array it owns
    (directly, in a tuple, or as a static BVH's points), a host copy and its pointer; a BVH's id."""
    record = {}
    for field in dataclasses.fields(model):
        value = getattr(model, field.name)
        record[field.name] = ("identity", id(value))
        items = value if isinstance(value, tuple) else (value,)
        for j, item in enumerate(items):
            key = f"{field.name}[{j}]"
            record[key + " identity"] = id(item)
            if isinstance(item, wp.Mesh):
                record[key + " bvh id"] = item.id
                record[key + " points identity"] = id(item.points)
                item = item.points
            if isinstance(item, wp.array):
                record[key + " ptr"] = item.ptr
                record[key] = item.numpy().tobytes()
    return record


def moving_scene():
    """A sheet met by a sphere moved (and swollen) by its points, a box moved by its transform and
    a capsule moved by its end points, over 5 frames; the Deformer runs pass 2 inside its solve."""
    sheet, counts, indices = grid_sheet(21, 2.0)
    sphere, sphere_faces = icosphere(0.35, 2)
    cube, cube_faces = box([-0.2, -0.2, -0.2], [0.2, 0.2, 0.2])
    colliders = [
        MeshCollider(sphere_faces, lambda t: sphere * (1.0 + 0.05 * t) + [0.0, 0.0, 0.45 - 0.1 * t],
                     thickness=0.02, friction_static=0.3, friction_kinetic=0.2),
        MeshCollider(cube_faces, cube, transform=lambda t: translation([0.6, 0.5, 0.3 - 0.08 * t]), thickness=0.02),
        CapsuleCollider(lambda t: np.array([[-0.8, -0.6, 0.25 - 0.08 * t], [-0.4, -0.6, 0.25 - 0.08 * t]]), 0.12,
                        thickness=0.02),
    ]
    assert not colliders[0].rigid and colliders[1].rigid
    deformer = pw.Deformer(sheet, counts, indices, config=meshes.pyramid_config(iterations=10))
    return sheet, colliders, deformer


def test_frames_of_moving_colliders_leave_the_collision_model_unchanged():
    sheet, colliders, deformer = moving_scene()
    pipeline = CollisionPipeline(colliders, len(sheet), substeps=3)
    model = pipeline.model
    before = snapshot(model)
    assert len(before) > 40 and model.rigid_bvh[1] is not None and model.rigid_bvh[0] is None
    previous, reports = None, []
    for f in range(5):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        resolved = pipeline.resolve_input(previous, sheet)
        previous = deformer.solve(resolved, contacts=pipeline)
        reports.append(pipeline.frame_report())
    # the frames did pose and collide: the sphere's BVHs (state) hold its last pose, every collider pushed
    assert sum(r["pass1_resolved"] for r in reports) > 20 and sum(r["pass2_resolved"] for r in reports) > 0
    state = pipeline.state
    assert state.mesh_bvh[1] is None and state.mesh_bvh_start[0] is not None and state.mesh_swept[0] is not None
    np.testing.assert_allclose(state.mesh_bvh[0].points.numpy(), colliders[0].points_at(4), atol=1e-6)
    for center, radius in (([0.6, 0.5], 0.25), ([-0.6, -0.6], 0.15)):  # under the box; under the capsule
        near = np.linalg.norm(sheet[:, :2] - center, axis=1) < radius
        assert previous[near, 2].min() < -0.01
    after = snapshot(model)
    changed = [key for key in before if before[key] != after[key]]
    assert not changed, f"a frame changed the collision model: {changed}"
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.local_lower = model.local_upper


def test_the_state_shares_no_array_with_the_model():
    """No array of the state, nor the points of a BVH it refits, is one of the model's: the state's
    BVHs are built over copies of the model's rest points."""
    sheet, colliders, _ = moving_scene()
    pipeline = CollisionPipeline(colliders, len(sheet))
    pipeline.begin_frame(0, 1)
    model_ptrs = {a.ptr for a in model_arrays(pipeline.model)}
    state_arrays = [v for v in vars(pipeline.state).values() if isinstance(v, wp.array)]
    state_arrays += [m.points for m in pipeline.state.mesh_bvh + pipeline.state.mesh_bvh_start if m is not None]
    assert model_ptrs.isdisjoint(a.ptr for a in state_arrays)


def model_arrays(model):
    """Every device array the model owns, the static BVHs' points included."""
    for field in dataclasses.fields(model):
        value = getattr(model, field.name)
        for item in value if isinstance(value, tuple) else (value,):
            if isinstance(item, wp.Mesh):
                yield item.points
            elif isinstance(item, wp.array):
                yield item
