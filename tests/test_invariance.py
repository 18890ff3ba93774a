"""The same surface deforms the same whatever a face's first corner, its winding or where the mesh
stands, and the production defaults leave the rest pose, a rigid motion and a similarity of the
scene where they are (docs/invariance.md)."""

import meshes
import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, Vt
from usd_test_helpers import composed_world_points

import pyramid_warp as pw
from pyramid_warp import scenes
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.cli import main
from pyramid_warp.core.hinges import build_hinges
from pyramid_warp.core.bind import FreezeReason
from pyramid_warp.core.model import enclosed_volume
from pyramid_warp.solver.probes import vertex_frames

DEVICES = ["cpu", pytest.param("cuda:0", marks=pytest.mark.cuda)]
POLYGONS = {"quads": lambda: meshes.quad_sphere(6), "triangles": lambda: meshes.icosphere(2),
            "ngons": lambda: meshes.polygon_sphere(2)}


def deformed(points, counts, indices, pose, device="cpu", **settings):
    """The production defaults' result for ``pose`` (``settings`` changed)."""
    return pw.Deformer(points, counts, indices, config=pw.SolverConfig(**settings), device=device).solve(pose)


def off(a, b, points):
    """Largest distance between two results, as a share of the mesh's diagonal."""
    return float(np.abs(a - b).max() / meshes.diagonal(points))


def far_motion(points, seed):
    """A rotation and a translation of five diagonals."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=3)
    return meshes.random_rotation(rng), 5.0 * meshes.diagonal(points) * direction / np.linalg.norm(direction)


# ----------------------------------------------------------------------------- what is built


def test_hinges_and_volume_triangles_do_not_depend_on_the_first_corner():
    points, counts, indices = meshes.polygon_sphere(2)
    rotated = meshes.rotated_corners(counts, indices, seed=3)
    as_given, turned = (build_hinges(counts, i, points) for i in (indices, rotated))
    np.testing.assert_array_equal(as_given.vertices, turned.vertices)
    np.testing.assert_allclose(as_given.share, turned.share, rtol=1e-15)
    np.testing.assert_array_equal(as_given.rest_angle, turned.rest_angle)
    # Every polygon's bend is measured once: its diagonals' shares and its edges' add up to one a
    # diagonal of each fan and one an edge.
    edges = len(pw.build_topology(len(points), counts, indices).edges)
    np.testing.assert_allclose(as_given.share.sum(), edges + np.sum(counts - 3), rtol=1e-12)
    # The volume is the mean of every fan's, the centroid fan's (an independent float64 reference).
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    reference = 0.0
    for start, count in zip(starts, counts):
        corners = points[indices[start:start + count]]
        reference += np.dot(corners.mean(axis=0), np.cross(corners, np.roll(corners, -1, axis=0)).sum(axis=0)) / 6.0
    for listed in (indices, rotated):
        assert abs(enclosed_volume(pw.build_topology(len(points), counts, listed), points, "cpu") - reference) <= 1e-14 * abs(reference)


# ----------------------------------------------------------------------------- the rows


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", POLYGONS)
def test_a_face_deforms_the_same_from_whichever_corner_its_list_starts(name, device):
    points, counts, indices = POLYGONS[name]()
    pose = meshes.joint_bend(points)
    given = deformed(points, counts, indices, pose, device)
    assert off(given, pose, points) > 1e-3  # the constraints really move the pose
    rotated = deformed(points, counts, meshes.rotated_corners(counts, indices, seed=1), pose, device)
    assert off(rotated, given, points) <= 1e-6


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", POLYGONS)
def test_reversed_winding_deforms_like_its_twin(name, device):
    # A leftHanded mesh lists its right-handed twin's faces with the winding reversed (from any corner).
    points, counts, indices = POLYGONS[name]()
    pose = meshes.joint_bend(points)
    given = deformed(points, counts, indices, pose, device)
    for listed in (meshes.reversed_winding(counts, indices),
                   meshes.rotated_corners(counts, meshes.reversed_winding(counts, indices), seed=2)):
        assert off(deformed(points, counts, listed, pose, device), given, points) <= 1e-6


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ["quads", "triangles", "ngons", "open-triangles"])
def test_a_translation_far_from_the_origin_moves_the_result_with_it(name, device):
    points, counts, indices = meshes.bumpy_grid(10) if name == "open-triangles" else POLYGONS[name]()
    pose = meshes.joint_bend(points)
    given = deformed(points, counts, indices, pose, device)
    _, translation = far_motion(points, seed=5)
    moved = deformed(points + translation, counts, indices, pose + translation, device)
    assert off(moved - translation, given, points) <= 1e-5


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ["quads", "triangles", "ngons", "open-triangles"])
def test_a_rigid_motion_far_from_the_origin_moves_the_result_with_it(name, device):
    # The open triangle grid is where world-axis probe noise froze other vertices once turned.
    points, counts, indices = meshes.bumpy_grid(10) if name == "open-triangles" else POLYGONS[name]()
    pose = meshes.joint_bend(points)
    given = deformed(points, counts, indices, pose, device)
    rotation, translation = far_motion(points, seed=5)
    moved = deformed(points @ rotation.T + translation, counts, indices, pose @ rotation.T + translation, device)
    assert off((moved - translation) @ rotation, given, points) <= 1e-5


@pytest.mark.parametrize("name", ["open-triangles", "ngons"])
def test_the_bind_probes_decide_the_same_for_a_turned_and_moved_rest_pose(name):
    # Both meshes have vertices the stability probe freezes; the decisions are the mesh's own.
    points, counts, indices = meshes.bumpy_grid(10) if name == "open-triangles" else POLYGONS[name]()
    given = pw.Deformer(points, counts, indices, device="cpu")
    given.solve(points)
    assert given.stats.frozen_reasons.get(FreezeReason.UNSTABLE.description, 0) > 0
    for seed in (5, 11):
        rotation, translation = far_motion(points, seed=seed)
        moved_rest = points @ rotation.T + translation
        moved = pw.Deformer(moved_rest, counts, indices, device="cpu")
        moved.solve(moved_rest)
        np.testing.assert_array_equal(moved.stats.frozen_vertices, given.stats.frozen_vertices)
        assert moved.stats.rho == given.stats.rho > 0.0
        assert moved.height_mode == given.height_mode


def test_the_probes_vertex_frames_turn_with_the_rest_pose_whatever_the_listing():
    points, counts, indices = meshes.polygon_sphere(2)
    frames = vertex_frames_of(points, counts, indices)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", frames, frames), np.broadcast_to(np.eye(3), frames.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-12)
    rotation, translation = far_motion(points, seed=3)
    np.testing.assert_allclose(vertex_frames_of(points @ rotation.T + translation, counts, indices),
                               np.einsum("ij,njk->nik", rotation, frames), atol=1e-9)
    relisted = meshes.rotated_corners(counts, meshes.reversed_winding(counts, indices), seed=2)
    np.testing.assert_allclose(vertex_frames_of(points, counts, relisted), frames, atol=1e-15)


def vertex_frames_of(points, counts, indices):
    topology = pw.build_topology(len(points), counts, indices)
    return vertex_frames(points, topology.ring_offsets, topology.ring_neighbors)


def _write_stage(path, points, counts, indices, pose, parent_matrix=None, orientation=None):
    """``/World/Skin`` at rest on frame 1 and in ``pose`` on frame 2 (time-sampled points), with
    ``orientation`` authored when given."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(2)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    if parent_matrix is not None:
        world.AddTransformOp().Set(Gf.Matrix4d(*np.asarray(parent_matrix, float).ravel()))
    mesh = UsdGeom.Mesh.Define(stage, "/World/Skin")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if orientation is not None:
        mesh.CreateOrientationAttr(orientation)
    for frame, p in ((1, points), (2, pose)):
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.asarray(p, np.float32)), frame)
    stage.GetRootLayer().Export(str(path))
    return path


def test_the_command_deforms_the_same_surface_the_same(tmp_path):
    points, counts, indices = meshes.polygon_sphere(2)
    points = points.astype(np.float32).astype(np.float64)  # what the stage holds
    pose = meshes.joint_bend(points).astype(np.float32).astype(np.float64)
    rotation, translation = far_motion(points, seed=8)
    matrix = np.eye(4)
    matrix[:3, :3], matrix[3, :3] = rotation.T, translation  # row vectors: p -> p R^T + T
    stages = {"given": _write_stage(tmp_path / "given.usda", points, counts, indices, pose),
              "moved": _write_stage(tmp_path / "moved.usda", points, counts, indices, pose, parent_matrix=matrix),
              "rotated": _write_stage(tmp_path / "rotated.usda", points, counts,
                                      meshes.rotated_corners(counts, indices, seed=4), pose),
              # The left-handed twin: the same surface, its faces listed with the winding reversed.
              "left-handed": _write_stage(tmp_path / "left.usda", points, counts,
                                          meshes.reversed_winding(counts, indices), pose, orientation=UsdGeom.Tokens.leftHanded)}
    out = {}
    for name, source in stages.items():
        target = tmp_path / f"{name}.usdc"
        assert main(["deform", str(source), "-o", str(target), "--quiet", "--device", "cpu"]) == 0
        out[name] = composed_world_points(Usd.Stage.Open(str(tmp_path / f"{name}.preview.usda")), "/World/Skin", 2)
    assert off(out["given"], pose, points) > 1e-3
    assert off(out["rotated"], out["given"], points) <= 1e-6
    assert off(out["left-handed"], out["given"], points) <= 1e-6
    assert off((out["moved"] - translation) @ rotation, out["given"], points) <= 1e-5


def test_the_command_follows_a_turned_and_moved_open_grid(tmp_path):
    # The open triangle grid's probes freeze vertices: the parent transform must not change which.
    points, counts, indices = meshes.bumpy_grid(10)
    points = points.astype(np.float32).astype(np.float64)
    pose = meshes.joint_bend(points).astype(np.float32).astype(np.float64)
    rotation, translation = far_motion(points, seed=5)
    matrix = np.eye(4)
    matrix[:3, :3], matrix[3, :3] = rotation.T, translation
    out = {}
    for name, parent in (("given", None), ("moved", matrix)):
        source = _write_stage(tmp_path / f"{name}.usda", points, counts, indices, pose, parent_matrix=parent)
        assert main(["deform", str(source), "-o", str(tmp_path / f"{name}.usdc"), "--quiet", "--device", "cpu"]) == 0
        out[name] = composed_world_points(Usd.Stage.Open(str(tmp_path / f"{name}.preview.usda")), "/World/Skin", 2)
    assert off(out["given"], pose, points) > 1e-3
    assert off((out["moved"] - translation) @ rotation, out["given"], points) <= 1e-5


@pytest.mark.parametrize("scene, skin", [("belly.usda", "/Belly/Skin"), ("arm.usda", "/Arm/Body")])
def test_the_example_scenes_deform_the_same_from_rotated_corner_lists(tmp_path, scene, skin):
    # The belly is pressed by a sphere collider; the arm is skinned with UsdSkel.
    source = scenes.SCENES[scene.split(".")[0]][0](tmp_path / scene)
    stage = Usd.Stage.Open(str(source))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(skin))
    counts, indices = np.array(mesh.GetFaceVertexCountsAttr().Get()), np.array(mesh.GetFaceVertexIndicesAttr().Get())
    rotated = tmp_path / f"rotated_{scene}"
    rotated_stage = Usd.Stage.CreateNew(str(rotated))
    rotated_stage.GetRootLayer().subLayerPaths.append(str(source))
    rotated_mesh = UsdGeom.Mesh(rotated_stage.OverridePrim(skin))
    rotated_mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(meshes.rotated_corners(counts, indices, seed=3).astype(np.int32)))
    rotated_stage.SetDefaultPrim(rotated_stage.GetPrimAtPath(stage.GetDefaultPrim().GetPath()))
    rotated_stage.GetRootLayer().Save()
    previews = [Usd.Stage.Open(deform(DeformOptions(input=path, output=tmp_path / f"{path.stem}.usdc", device="cpu"))["preview"])
                for path in (source, rotated)]
    frames = range(int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode()) + 1)
    given = [composed_world_points(previews[0], skin, t) for t in frames]
    assert max(off(g, composed_world_points(stage, skin, t), g) for g, t in zip(given, frames)) > 1e-3
    assert max(off(composed_world_points(previews[1], skin, t), g, g) for g, t in zip(given, frames)) <= 1e-6


# ----------------------------------------------------------------------------- exactness


EXACT_MESHES = {"bunny": meshes.bunny, "open-quad-grid": lambda: meshes.bumpy_grid(12, quads=True)}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", EXACT_MESHES)
def test_the_defaults_leave_the_rest_pose_and_a_rigid_motion_where_they_are(name, device):
    points, counts, indices = EXACT_MESHES[name]()
    d = pw.Deformer(points, counts, indices, device=device)
    assert d.solver.uses_bending and d.solver.uses_edges
    assert off(d.solve(points), points, points) <= 1e-6
    rotation, _ = far_motion(points, seed=6)
    moved = points @ rotation.T + 0.3 * meshes.diagonal(points)
    assert off(d.solve(moved), moved, points) <= 1e-5


SIMILAR_MESHES = {"polygon-sphere": lambda: meshes.polygon_sphere(2), "open-quad-grid": EXACT_MESHES["open-quad-grid"]}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", SIMILAR_MESHES)
def test_a_similarity_of_the_scene_with_scale_safe_heights_is_followed(name, device):
    # Edge strain and volume hold the rest size by design, so it is the scene (rest and input) that
    # is scaled: the scaled result must be the result scaled.
    points, counts, indices = SIMILAR_MESHES[name]()
    pose = meshes.joint_bend(points)
    given = deformed(points, counts, indices, pose, device, height_mode="scale_safe")
    rotation, translation = far_motion(points, seed=7)
    for scale in (1e-3, 1e3):
        def similar(p):
            return scale * p @ rotation.T + scale * translation

        d = pw.Deformer(similar(points), counts, indices, device=device, config=pw.SolverConfig(height_mode="scale_safe"))
        assert off(d.solve(similar(points)), similar(points), similar(points)) <= 1e-6
        assert off(d.solve(similar(pose)), similar(given), similar(points)) <= 1e-5
