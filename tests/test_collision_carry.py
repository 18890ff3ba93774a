"""A fast collider pressing into the skin short of its middle and ploughing across it, then leaving:
the skin slides round it instead of being carried, and what it has left is back on its input at the
next frame (dynamics off), converging as the collision substeps rise.  Checked against exact inside
tests and the input (numpy only)."""

import functools

import numpy as np
import pytest
from collision_scenes import convex_depth, grid_sheet, icosphere, translation
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

import pyramid_warp as pw
from pyramid_warp.collision import CollisionPipeline, MeshCollider, SphereCollider

THICKNESS = 0.02
RADIUS = 0.5
PRESS = 0.2  # into the sheet: 0.3 short of the collider's middle
SPEED = 0.5  # a frame: the collider's radius
FRAMES = 11  # it starts off the sheet's left edge and ends off its right one
#: Farther than this from the collider's surface a vertex is out of contact: only the solve's soft
#: spread of the dent may move it.
CLEAR = 3.0 * THICKNESS


def center(t):
    return np.array([-2.25 + SPEED * t, 0.0, RADIUS - PRESS])


def make_collider(kind):
    if kind == "sphere":
        depth = lambda p, f: RADIUS - np.linalg.norm(p - center(f), axis=1)  # noqa: E731
        return SphereCollider(center, RADIUS, thickness=THICKNESS), depth
    vertices, faces = icosphere(RADIUS, 3)
    collider = MeshCollider(faces, vertices, transform=lambda t: translation(center(t)), thickness=THICKNESS)
    return collider, lambda p, f: convex_depth(p, vertices + center(f), faces)


@functools.lru_cache(maxsize=None)
def sheet():
    return grid_sheet(21, 3.0)


@functools.lru_cache(maxsize=None)
def deformer():
    return pw.Deformer(*sheet())


@functools.lru_cache(maxsize=None)
def solved(kind, substeps):
    """The product's frame loop (pass 1, then the solve with pass 2) over the shot: every frame's
    output."""
    points, counts, indices = sheet()
    collider, _ = make_collider(kind)
    pipeline = CollisionPipeline([collider], len(points), substeps=substeps, face_vertex_counts=counts,
                                 face_vertex_indices=indices)
    previous, outputs = None, []
    for f in range(FRAMES):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        previous = deformer().solve(pipeline.resolve_input(previous, points), contacts=pipeline)
        outputs.append(previous)
    return outputs


@pytest.mark.parametrize("substeps", [4, 16])
@pytest.mark.parametrize("kind", ["sphere", "mesh_transform"])
def test_skin_a_ploughing_collider_has_left_returns_to_its_input(kind, substeps):
    points = sheet()[0]
    _, depth = make_collider(kind)
    pressed = 0
    for f, out in enumerate(solved(kind, substeps)):
        assert np.isfinite(out).all()
        inside = depth(out, f)
        assert inside.max() < -0.9 * THICKNESS, f"frame {f}: a vertex is inside the collider"
        pressed += int(np.count_nonzero(depth(points, f) > 0.0))
        off = np.linalg.norm(out - points, axis=1)
        clear = inside < -CLEAR
        # (the pyramid constraints spread the dent a little beyond the contact; carried skin is off
        # by the collider's travel)
        assert off[clear].max() < 0.1, f"frame {f}: vertex {np.flatnonzero(clear)[off[clear].argmax()]} is held"
        if center(f)[0] - RADIUS > points[:, 0].max() + CLEAR:  # the collider has left the sheet
            np.testing.assert_allclose(out, points, atol=1e-4, err_msg=f"frame {f}")
    assert pressed > 100  # the input lies inside the collider on most frames


@pytest.mark.parametrize("kind", ["sphere", "mesh_transform"])
def test_ploughing_converges_as_the_substeps_rise(kind):
    for f, (coarse, fine) in enumerate(zip(solved(kind, 4), solved(kind, 16))):
        assert np.abs(coarse - fine).max() < 0.05, f"frame {f}"


def test_skin_faces_are_checked():
    points, counts, indices = sheet()
    collider, _ = make_collider("sphere")
    with pytest.raises(ValueError, match="both"):
        CollisionPipeline([collider], len(points), face_vertex_counts=counts)
    with pytest.raises(ValueError, match=r"\[0, 441\)"):
        CollisionPipeline([collider], len(points), face_vertex_counts=counts, face_vertex_indices=indices + 1)


def test_the_deform_command_lets_skin_a_ploughing_ball_has_left_back_to_its_input(tmp_path):
    # The same shot as a stage through pw.deform_stage (the command's path, which tells pass 1 the
    # skin's faces): the output is back on the input once the ball has left, and held nowhere.  (The
    # sheet drifts along y, so that it has an animation to deform; compared in its own space.)
    points, counts, indices = sheet()
    drift = lambda f: np.array([0.0, 0.01 * f, 0.0])  # noqa: E731
    stage = Usd.Stage.CreateNew(str(tmp_path / "plough.usda"))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(FRAMES - 1)
    skin = UsdGeom.Mesh.Define(stage, "/World/Sheet")
    skin.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    skin.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)))
    skin.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)))
    skin.GetPrim().CreateAttribute("pyramid:role", Sdf.ValueTypeNames.String, custom=True).Set("skin")
    carry = skin.AddTranslateOp()
    for f in range(FRAMES):
        carry.Set(Gf.Vec3d(*drift(f)), f)
    ball = UsdGeom.Sphere.Define(stage, "/World/Ball")
    ball.CreateRadiusAttr(RADIUS)
    ball.GetPrim().CreateAttribute("pyramid:thickness", Sdf.ValueTypeNames.Float, custom=True).Set(THICKNESS)
    move = ball.AddTranslateOp()
    for f in range(FRAMES):
        move.Set(Gf.Vec3d(*center(f)), f)
    stage.GetRootLayer().Save()

    report = pw.deform_stage(tmp_path / "plough.usda", tmp_path / "out.usda", colliders=("/World/Ball",),
                             device="cpu")
    composed = Usd.Stage.Open(report["preview"])
    preview = UsdGeom.Mesh(composed.GetPrimAtPath("/World/Sheet"))
    for f in range(FRAMES):
        out = np.asarray(preview.GetPointsAttr().Get(f), np.float64)
        gap = np.linalg.norm(out - (center(f) - drift(f)), axis=1) - RADIUS
        assert gap.min() > 0.9 * THICKNESS, f"frame {f}: a vertex is inside the ball"
        off = np.linalg.norm(out - points, axis=1)
        assert off[gap > CLEAR].max() < 0.1, f"frame {f}: skin the ball does not touch is held"
        if center(f)[0] - RADIUS > points[:, 0].max() + CLEAR:
            np.testing.assert_allclose(out, points, atol=1e-4, err_msg=f"frame {f}")
