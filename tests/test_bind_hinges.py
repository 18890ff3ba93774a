"""The bind's bending hinges on the device (``kernels/bind.py``: sorts, rest angles, sensitivities,
per-vertex slots) against the NumPy float64 reference (``bind_reference.host_hinges``), and the
solve they give against the one the reference's hinges give."""

import copy

from devices import ON_EVERY_DEVICE
import meshes
import numpy as np
import pytest
import warp as wp
from usd_test_helpers import asset

import pyramid_warp as pw
from bind_reference import host_hinges
from pyramid_warp.core.hinges import build_hinges, counting_pass, radix_pass, stable_order
from pyramid_warp.core.topology import weld_vertices
from pyramid_warp.scenes import tube_mesh
from pyramid_warp.solver.pyramid import PyramidSolver

TOPOLOGY_FIELDS = ("vertices", "share", "offsets", "hinge", "role", "corner_slot")


def open_grid_with_degenerate_triangles():
    """A bumpy open triangle grid with collapsed triangles: a vertex moved onto its neighbour (a
    zero-length edge), one onto the line through two neighbours (zero-area triangles) and one
    nearly so (a sliver just above the collapse threshold)."""
    points, counts, indices = meshes.bumpy_grid(12)
    points = points.copy()
    triangles = indices.reshape(-1, 3)
    a, b, c = triangles[40]
    points[a] = points[b]
    a, b, c = triangles[90]
    points[c] = 0.3 * points[a] + 0.7 * points[b]
    a, b, c = triangles[150]
    edge = points[b] - points[a]
    normal = np.cross(edge, [0.0, 0.0, 1.0])
    points[c] = 0.5 * (points[a] + points[b]) + 1e-9 * normal
    return points, counts, indices


def grid_with_a_fin_and_a_flipped_face():
    """A triangle grid with a third face on one interior edge (a fin: no hinge there) and one face
    wound against its neighbours (its edges are no hinges either)."""
    points, counts, indices = meshes.bumpy_grid(10)
    triangles = indices.reshape(-1, 3).copy()
    a, b, _ = triangles[44]
    fin_tip = len(points)
    points = np.vstack([points, 0.5 * (points[a] + points[b]) + [0.0, 0.0, 0.3]])
    triangles[100] = triangles[100, ::-1]
    triangles = np.vstack([triangles, [a, b, fin_tip]])
    return points, np.full(len(triangles), 3), triangles.ravel()


def quad_tube():
    return tube_mesh(24, 16, 6.0, 1.0)


def cesium_man():
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(asset("CesiumMan.usdz")))
    mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    # Bound as the Deformer binds it: the glTF seams welded.
    welding = weld_vertices(points, counts, indices, pw.SolverConfig().weld_tolerance * meshes.diagonal(points))
    return welding.collapse(points), welding.face_vertex_counts, welding.face_vertex_indices


MESHES = {"quad tube": quad_tube, "open grid, degenerate triangles": open_grid_with_degenerate_triangles,
          "fin and flipped face": grid_with_a_fin_and_a_flipped_face,
          "polygons": lambda: meshes.polygon_sphere(2), "CesiumMan": cesium_man}


def assert_hinges_agree(ours, reference, angle_tolerance=1e-13):
    for field in TOPOLOGY_FIELDS:
        np.testing.assert_array_equal(getattr(ours, field), getattr(reference, field), err_msg=field)
        assert getattr(ours, field).dtype == getattr(reference, field).dtype, field
    # Angles are O(1) radians, compared on the circle: a hinge folded flat onto itself is pi or -pi by
    # the sign of a zero.  Sensitivities are relative to their median.
    difference = np.angle(np.exp(1j * (ours.rest_angle - reference.rest_angle)))
    assert np.abs(difference).max() <= angle_tolerance
    np.testing.assert_allclose(ours.sensitivity, reference.sensitivity, rtol=1e-13)


@ON_EVERY_DEVICE
@pytest.mark.parametrize("mesh", list(MESHES))
def test_the_device_hinges_agree_with_the_numpy_reference(mesh, device):
    points, counts, indices = MESHES[mesh]()
    reference = host_hinges(counts, indices, points)
    assert reference.count > 100
    # CUDA contracts products into fused multiply-adds: the near-folded hinges of nearly degenerate
    # triangles (the open grid's, the polygon sphere's) round their angle up to ~4e-9 apart there.
    tolerance = 1e-8 if wp.get_device(device).is_cuda else 1e-13
    assert_hinges_agree(build_hinges(counts, indices, points, device), reference, tolerance)


def test_a_fin_and_a_flipped_face_lose_their_hinges():
    points, counts, indices = grid_with_a_fin_and_a_flipped_face()
    intact = meshes.bumpy_grid(10)
    hinges = build_hinges(counts, indices, points)
    # The fin's edge and the flipped face's three edges, both pairings of each lost.
    assert build_hinges(intact[1], intact[2], intact[0]).count - hinges.count == 4
    assert np.all(hinges.vertices < len(points) - 1)  # the fin's tip is in no hinge


def test_the_reference_leaves_the_collapsed_hinges_out():
    # The degenerate grid exercises the validity test: its collapsed triangles lose their hinges.
    points, counts, indices = open_grid_with_degenerate_triangles()
    intact = meshes.bumpy_grid(12)[0]
    assert host_hinges(counts, indices, points).count < host_hinges(counts, indices, intact).count
    hinges = build_hinges(counts, indices, points)
    assert np.all(np.isfinite(hinges.rest_angle)) and np.all(np.isfinite(hinges.sensitivity))


@pytest.mark.parametrize("sort_pass", [counting_pass, radix_pass])
def test_the_sort_passes_are_stable(sort_pass):
    # Few distinct keys: every run of ties must keep its order.
    rng = np.random.default_rng(3)
    keys = rng.integers(0, 37, 5000).astype(np.int32)
    order = rng.permutation(5000).astype(np.int32)
    arguments = (keys, order, 37) if sort_pass is counting_pass else (keys, order, 37, "cpu")
    np.testing.assert_array_equal(sort_pass(*arguments), order[np.argsort(keys[order], kind="stable")])


@ON_EVERY_DEVICE
def test_stable_order_is_a_lexicographic_sort_of_the_columns(device):
    rng = np.random.default_rng(4)
    columns = [rng.integers(0, 9, 20000).astype(np.int32) for _ in range(3)]
    np.testing.assert_array_equal(stable_order(columns, 9, device), np.lexsort(columns[::-1]))


def test_the_solve_is_the_reference_hinges_solve():
    # float64, the defaults: the solve with the device-built hinges is the one with the reference's.
    rest, counts, indices = quad_tube()
    config = pw.SolverConfig(precision="float64", iterations=60)
    ours = pw.Deformer(rest, counts, indices, config=config)
    model = ours.model
    theirs = copy.copy(ours)
    theirs._attach_solver(PyramidSolver(model, config, hinges=host_hinges(
        model.topology.face_vertex_counts, model.topology.face_vertex_indices, model.rest_points)))
    theirs.solver.set_scale_safe(ours.solver.scale_safe)
    bend = np.clip((rest[:, 0] - 2.0) / 2.0, 0.0, 1.0)[:, None]
    angle = 0.6
    turn = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    pivot = np.array([3.0, 0.0, 0.0])
    pose = (1.0 - bend) * rest + bend * ((rest - pivot) @ turn.T + pivot)
    solved, expected = ours.solve(pose), theirs.solve(pose)
    assert np.abs(solved - pose).max() > 1e-3 * meshes.diagonal(rest)  # the constraints moved it
    assert np.abs(solved - expected).max() <= 1e-12 * meshes.diagonal(rest)
