"""Reading colliders from a Usd.Stage: prim types, animated transforms and points, settings
attributes, and clear errors naming the prim."""

import numpy as np
import pytest
from collision_scenes import box, convex_depth
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from pyramid_warp.collision import (
    DEFAULT_THICKNESS_FRACTION,
    CollisionPipeline,
    MeshCollider,
)
from pyramid_warp.core.topology import triangulate
from pyramid_warp.usd.colliders import read_colliders


def make_stage():
    stage = Usd.Stage.CreateInMemory()
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(2)
    UsdGeom.Xform.Define(stage, "/World")

    ball = UsdGeom.Sphere.Define(stage, "/World/Ball")
    ball.CreateRadiusAttr(0.5)
    translate = ball.AddTranslateOp()
    for f in range(3):
        translate.Set(Gf.Vec3d(0.3 * f, 0.0, 0.0), f)
    ball.GetPrim().CreateAttribute("pyramid:thickness", Sdf.ValueTypeNames.Float, custom=True).Set(0.02)
    ball.GetPrim().CreateAttribute("pyramid:frictionStatic", Sdf.ValueTypeNames.Double, custom=True).Set(0.5)

    parent = UsdGeom.Xform.Define(stage, "/World/Scaled")
    parent.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
    pill = UsdGeom.Capsule.Define(stage, "/World/Scaled/Pill")
    pill.CreateAxisAttr("Z")
    pill.CreateHeightAttr(1.0)
    pill.CreateRadiusAttr(0.2)

    vertices, faces = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    body = UsdGeom.Mesh.Define(stage, "/World/Body")
    body.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
    body.CreateFaceVertexIndicesAttr(Vt.IntArray(faces.ravel().tolist()))
    points = body.CreatePointsAttr()
    for f in range(3):
        points.Set(Vt.Vec3fArray.FromNumpy((vertices * (1.0 + 0.1 * f)).astype(np.float32)), f)
    rotate = body.AddRotateZOp()
    for f in range(3):
        rotate.Set(30.0 * f, f)

    block = UsdGeom.Cube.Define(stage, "/World/Block")
    block.CreateSizeAttr(2.0)
    block.AddTranslateOp().Set(Gf.Vec3d(0.0, 5.0, 0.0))
    return stage


def test_reads_spheres_capsules_cubes_and_animated_meshes_in_world_space():
    stage = make_stage()
    ball, pill, body, block = read_colliders(stage, ["/World/Ball", "/World/Scaled/Pill", "/World/Body", "/World/Block"])

    a, b, r = ball.pose(2.0)
    np.testing.assert_allclose([a, b], [[0.6, 0, 0], [0.6, 0, 0]], atol=1e-12)
    assert r == pytest.approx(0.5)
    assert ball.settings.thickness == pytest.approx(0.02)
    assert ball.settings.friction_static == pytest.approx(0.5) and ball.settings.friction_kinetic == 0.0

    a, b, r = pill.pose(0.0)
    np.testing.assert_allclose([a, b], [[0, 0, -1.0], [0, 0, 1.0]], atol=1e-12)  # height 1 scaled x2
    assert r == pytest.approx(0.4)
    # default thickness: 0.01 of the bounding-box diagonal (0.8 x 0.8 x 2.8)
    assert pill.settings.thickness == pytest.approx(DEFAULT_THICKNESS_FRACTION * np.sqrt(0.8**2 + 0.8**2 + 2.8**2))

    vertices, _ = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    c, s = np.cos(np.deg2rad(60.0)), np.sin(np.deg2rad(60.0))
    expected = (vertices * 1.2) @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # row vectors: p @ R
    np.testing.assert_allclose(body.points_at(2.0), expected, atol=1e-6)
    assert body.closed

    assert block.closed and len(block.triangles) == 12
    corners = block.points_at(0.0)
    np.testing.assert_allclose(corners.min(0), [-1, 4, -1])
    np.testing.assert_allclose(corners.max(0), [1, 6, 1])


def test_pipeline_from_stage_pushes_a_point_out_of_the_moving_ball():
    stage = make_stage()
    points = np.array([[0.6, 0.1, 0.0], [0.0, 5.2, 0.3], [3.0, 3.0, 3.0]])
    pipeline = CollisionPipeline(read_colliders(stage, ["/World/Ball", "/World/Block"]), num_skin_points=3)
    pipeline.begin_frame(None, 2.0)
    out = pipeline.resolve_input(None, points).numpy()
    assert np.linalg.norm(out[0] - [0.6, 0.0, 0.0]) == pytest.approx(0.52, abs=1e-6)
    # inside the cube (centre y = 5, half size 1): out through the nearest face, z = +1
    np.testing.assert_allclose(out[1], [0.0, 5.2, 1.0 + DEFAULT_THICKNESS_FRACTION * np.sqrt(12.0)], atol=1e-5)
    np.testing.assert_array_equal(out[2], points[2].astype(np.float32))


def test_unsupported_or_missing_prims_are_named():
    stage = make_stage()
    UsdGeom.Cone.Define(stage, "/World/Cone")
    with pytest.raises(ValueError, match="/World/Cone.*'Cone' is not supported"):
        read_colliders(stage, ["/World/Cone"])
    with pytest.raises(ValueError, match="/World/Nothing: no such prim"):
        read_colliders(stage, ["/World/Nothing"])
    stage.GetPrimAtPath("/World/Ball").GetAttribute("pyramid:thickness").Set(-1.0)
    with pytest.raises(ValueError, match="/World/Ball: thickness = -1.0"):
        read_colliders(stage, ["/World/Ball"])


def test_topology_change_between_frames_is_an_error_naming_prim_and_time():
    stage = make_stage()
    body = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Body"))
    indices = np.array(body.GetFaceVertexIndicesAttr().Get())
    body.GetFaceVertexIndicesAttr().Set(Vt.IntArray(indices.tolist()), 0.0)
    body.GetFaceVertexIndicesAttr().Set(Vt.IntArray(np.roll(indices, 3).tolist()), 2.0)
    pipeline = CollisionPipeline(read_colliders(stage, ["/World/Body"]), num_skin_points=4)
    pipeline.begin_frame(None, 0.0)
    with pytest.raises(ValueError, match="/World/Body: topology at time 2.0 differs"):
        pipeline.begin_frame(0.0, 2.0)


def test_analytic_shapes_refuse_non_uniform_scale():
    stage = make_stage()
    UsdGeom.Xformable(stage.GetPrimAtPath("/World/Ball")).AddScaleOp().Set(Gf.Vec3f(1.0, 2.0, 1.0))
    with pytest.raises(ValueError, match="/World/Ball: transform at time .* non-uniform scale"):
        read_colliders(stage, ["/World/Ball"])


def test_triangulation_honours_holes_and_left_handed_orientation():
    counts, indices = [4, 3, 5], [0, 1, 2, 3, 3, 2, 4, 0, 3, 4, 5, 6]
    np.testing.assert_array_equal(triangulate(counts, indices), [[0, 1, 2], [0, 2, 3], [3, 2, 4],
                                                                 [0, 3, 4], [0, 4, 5], [0, 5, 6]])
    np.testing.assert_array_equal(triangulate(counts, indices, holes=[0], left_handed=True),
                                  [[4, 2, 3], [4, 3, 0], [5, 4, 0], [6, 5, 0]])


def test_closed_meshes_are_oriented_outward_and_open_ones_left_alone():
    vertices, faces = box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    inward = MeshCollider(faces[:, ::-1], vertices)
    v0, v1, v2 = (vertices[inward.triangles[:, k]] for k in range(3))
    assert inward.closed and np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() > 0.0  # flipped to outward
    assert not MeshCollider(faces[1:], vertices).closed  # a face missing: open
    with pytest.raises(ValueError, match="triangle 0 indexes a point outside"):
        MeshCollider(np.array([[0, 1, 99]]), vertices)


def test_cubes_and_fixed_point_meshes_moved_by_their_transform_are_rigid():
    stage = Usd.Stage.CreateInMemory()
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(3)
    # a box stretched once (non-uniform scale, constant) and then spun and moved: rigid, with the
    # stretch baked into its points
    stretched = UsdGeom.Cube.Define(stage, "/Stretched")
    stretched.CreateSizeAttr(1.0)
    translate, rotate = stretched.AddTranslateOp(), stretched.AddRotateZOp()
    stretched.AddScaleOp().Set(Gf.Vec3f(3.0, 1.0, 0.5))
    for f in range(4):
        translate.Set(Gf.Vec3d(0.5 * f, 0.0, 1.0), f)
        rotate.Set(90.0 * f, f)
    # a box whose stretch is animated: moved by its points
    breathing = UsdGeom.Cube.Define(stage, "/Breathing")
    scale = breathing.AddScaleOp()
    for f in range(4):
        scale.Set(Gf.Vec3f(1.0 + 0.2 * f, 1.0, 1.0), f)
    # a mesh with animated points: moved by its points, whatever its transform
    vertices, faces = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    soft = UsdGeom.Mesh.Define(stage, "/Soft")
    soft.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
    soft.CreateFaceVertexIndicesAttr(Vt.IntArray(faces.ravel().tolist()))
    for f in range(4):
        soft.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy((vertices * (1.0 + 0.1 * f)).astype(np.float32)), f)

    stretched_c, breathing_c, soft_c = read_colliders(stage, ["/Stretched", "/Breathing", "/Soft"])
    assert stretched_c.rigid and not breathing_c.rigid and not soft_c.rigid
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    for f in (0.0, 1.0, 2.5):
        world = np.array(UsdGeom.Xformable(stage.GetPrimAtPath("/Stretched")).ComputeLocalToWorldTransform(f))
        expected = corners @ world[:3, :3] + world[3, :3]
        np.testing.assert_allclose(stretched_c.points_at(f), expected, atol=1e-9)
    # and it collides where USD puts it: a point inside the spun box at frame 1 is pushed out
    pipeline = CollisionPipeline([stretched_c], 1)
    pipeline.begin_frame(None, 1.0)
    inside = np.array([[0.5, 1.2, 1.0]])  # along the box's long axis, now along y
    assert convex_depth(inside, stretched_c.points_at(1.0), stretched_c.triangles)[0] > 0.2
    out = pipeline.resolve_input(None, inside).numpy().astype(np.float64)
    depth = convex_depth(out, stretched_c.points_at(1.0), stretched_c.triangles)[0]
    assert depth == pytest.approx(-stretched_c.settings.thickness, abs=1e-5)
