"""One-rings from half-edges, and the errors for invalid meshes."""

import meshes
import numpy as np
import pytest

import pyramid_warp as pw


@pytest.mark.parametrize("mesh", [meshes.icosphere(2), meshes.quad_sphere(4), meshes.mixed_cone(), meshes.bumpy_grid(6, True), meshes.tube(6, 8)])
def test_rings_are_cyclic_and_counter_clockwise(mesh):
    points, counts, indices = mesh
    topo = pw.build_topology(len(points), counts, indices)
    edges = set(map(tuple, topo.edges.tolist()))
    face_normal_sum = np.zeros((len(points), 3))
    tris = topo.triangles
    fn = np.cross(points[tris[:, 1]] - points[tris[:, 0]], points[tris[:, 2]] - points[tris[:, 0]])
    for c in range(3):
        np.add.at(face_normal_sum, tris[:, c], fn)
    for v in range(len(points)):
        ring = topo.ring_neighbors[topo.ring_offsets[v]:topo.ring_offsets[v + 1]]
        closed = not topo.is_boundary[v]
        pairs = zip(ring, np.roll(ring, -1)) if closed else zip(ring[:-1], ring[1:])
        # Consecutive ring neighbours share a face, so they are joined by an edge on triangle meshes;
        # on polygons they are at least distinct edge neighbours of v.
        for a, b in pairs:
            assert a != b
            if counts.max() == 3:
                assert (min(a, b), max(a, b)) in edges
        rel = points[ring] - points[v]
        turning = np.cross(rel, np.roll(rel, -1, axis=0)).sum(axis=0) if closed else np.cross(rel[:-1], rel[1:]).sum(axis=0)
        assert np.dot(turning, face_normal_sum[v]) > 0.0  # counter-clockwise about the winding normal


def _walked_rings(num_points, counts, indices):
    """Each vertex's ring by walking its corners one at a time (the definition, per vertex): from its
    smallest corner without a predecessor (an open fan) or else its smallest corner, on to the
    corner whose outgoing neighbour is this corner's incoming one."""
    starts = np.cumsum(counts) - counts
    corners = [(int(indices[s + k]), int(indices[s + (k + 1) % n]), int(indices[s + (k - 1) % n]))
               for s, n in zip(starts, counts) for k in range(n)]
    at = [[] for _ in range(num_points)]
    for c, (v, _, _) in enumerate(corners):
        at[v].append(c)
    rings, boundary = [], []
    for v in range(num_points):
        by_next = {corners[c][1]: c for c in at[v]}
        successor = {c: by_next.get(corners[c][2]) for c in at[v]}
        heads = sorted(set(at[v]) - set(successor.values()))
        walk = [heads[0] if heads else min(at[v])] if at[v] else []
        while walk and successor[walk[-1]] is not None and successor[walk[-1]] != walk[0]:
            walk.append(successor[walk[-1]])
        ring = [corners[c][1] for c in walk] + ([corners[walk[-1]][2]] if heads else [])
        rings.append(ring)
        boundary.append(bool(heads))
    return rings, boundary


def _open_mixed_mesh():
    """A bumpy quad grid with a hole, some quads split into triangles and a pentagon: open fans,
    several valences and face sizes."""
    points, counts, indices = meshes.bumpy_grid(7, quads=True)
    quads = indices.reshape(-1, 4)
    kept = np.delete(quads, [17], axis=0)  # a hole: an inner boundary
    faces = [list(q) for q in kept[:20]] + [t for q in kept[20:30] for t in ([q[0], q[1], q[2]], [q[0], q[2], q[3]])]
    faces += [list(q) for q in kept[30:]]
    return points, np.array([len(f) for f in faces]), np.concatenate(faces)


@pytest.mark.parametrize("mesh", [_open_mixed_mesh(), meshes.mixed_cone(), meshes.tube(6, 8), meshes.icosphere(2)])
def test_rings_match_a_walk_vertex_by_vertex(mesh):
    points, counts, indices = mesh
    topo = pw.build_topology(len(points), counts, indices)
    rings, boundary = _walked_rings(len(points), counts, indices)
    assert [topo.ring_neighbors[topo.ring_offsets[v]:topo.ring_offsets[v + 1]].tolist()
            for v in range(len(points))] == rings
    assert topo.is_boundary.tolist() == boundary


def test_boundary_fan_runs_from_boundary_to_boundary():
    points, counts, indices = meshes.bumpy_grid(4, quads=True)
    topo = pw.build_topology(len(points), counts, indices)
    assert topo.is_boundary.sum() == 12
    assert topo.ring_neighbors[topo.ring_offsets[1]:topo.ring_offsets[2]].tolist() == [2, 5, 0]
    assert topo.ring_neighbors[topo.ring_offsets[5]:topo.ring_offsets[6]].tolist() == [4, 1, 6, 9]


@pytest.mark.parametrize(
    "counts, indices, message",
    [
        ([3, 3, 3], [0, 1, 2, 0, 1, 3, 0, 1, 4], r"edge \(0, 1\) is shared by 3 faces"),
        ([3, 3], [0, 1, 2, 0, 3, 4], r"vertices \[0\] are non-manifold"),
        ([3, 3], [0, 1, 2, 0, 1, 3], r"edge \(0, 1\) is traversed in the same direction"),
        ([3, 2], [0, 1, 2, 3, 4], r"faces \[1\] have fewer than 3 vertices"),
        ([3], [0, 1, 9], r"outside \[0, 5\)"),
        ([3], [0, 1, 1], r"faces \[0\] use the same vertex twice"),
    ],
)
def test_invalid_meshes_name_the_offending_elements(counts, indices, message):
    with pytest.raises(ValueError, match=message):
        pw.build_topology(5, counts, indices)


def test_unused_vertices_get_empty_rings():
    topo = pw.build_topology(4, [3], [0, 1, 2])
    assert topo.valence.tolist() == [2, 2, 2, 0]


def test_freeze_policy_leaves_non_manifold_vertices_without_a_ring():
    # Two triangle fans sharing vertex 0 (a bow-tie) plus a fin: edge (5, 6) shared by three faces.
    counts = [3, 3, 3, 3, 3]
    indices = [0, 1, 2, 0, 3, 4, 5, 6, 7, 6, 5, 8, 5, 6, 9]
    topo = pw.build_topology(10, counts, indices, non_manifold="freeze")
    assert np.flatnonzero(topo.non_manifold).tolist() == [0, 5, 6]
    assert topo.valence[[0, 5, 6]].tolist() == [0, 0, 0]
    assert topo.valence[[1, 2, 3, 4]].tolist() == [2, 2, 2, 2]
    with pytest.raises(ValueError, match="freeze"):
        pw.build_topology(10, counts, indices)


def test_frozen_non_manifold_vertices_follow_the_input():
    points, counts, indices = meshes.icosphere(2)
    # Glue a second sphere to the first at one vertex: a bow-tie vertex in a closed mesh.
    other = points + np.array([2.0, 0.0, 0.0])
    shared = np.argmax(points[:, 0])
    joined_points = np.concatenate([points, other])
    second = indices + len(points)
    target = np.argmin(other[:, 0]) + len(points)
    second[second == target] = shared
    config = meshes.pyramid_config(non_manifold="freeze", iterations=30)
    d = pw.Deformer(joined_points, np.concatenate([counts, counts]), np.concatenate([indices, second]), config=config)
    assert shared in d.stats.frozen_vertices
    pose = joined_points * 1.05
    out = d.solve(pose)
    np.testing.assert_allclose(out[shared], pose[shared], atol=1e-6)
    assert np.isfinite(out).all()


def _fan_triangles_reference(counts, indices):
    """Every fan of every polygon by a loop: each triangle written from its smallest vertex, in the
    order of first appearance, its weight the sum of 1/n over the fans holding it (1 for a triangle)."""
    merged: dict[tuple, float] = {}
    start = 0
    for n in counts:
        face = [int(v) for v in indices[start:start + n]]
        start += n
        fans = [[(face[0], face[1], face[2])]] if n == 3 else [
            [(face[a], face[(a + s) % n], face[(a + s + 1) % n]) for s in range(1, n - 1)] for a in range(n)]
        for fan in fans:
            for tri in fan:
                turn = tri.index(min(tri))
                key = tri[turn:] + tri[:turn]
                merged[key] = merged.get(key, 0.0) + (1.0 if n == 3 else 1.0 / n)
    return np.array(list(merged), dtype=np.int32), np.array(list(merged.values()))


@pytest.mark.parametrize("mesh", ["polygon_sphere", "mixed_cone", "tube", "duplicates"])
def test_polygon_triangles_are_every_fan_merged_in_order_of_first_appearance(mesh):
    from pyramid_warp.core.topology import polygon_triangles, triangle_fans

    if mesh == "duplicates":  # a pentagon twice (one copy rotated), a hexagon, a quad over its triangle
        counts = np.array([5, 5, 6, 3, 4])
        indices = np.array([0, 1, 2, 3, 4, 2, 3, 4, 0, 1, 5, 6, 7, 8, 9, 10, 1, 3, 0, 0, 1, 3, 11])
    else:
        _, counts, indices = getattr(meshes, mesh)() if mesh != "tube" else meshes.tube(5, 7)
    triangles, weights = polygon_triangles(counts, indices)
    expected_triangles, expected_weights = _fan_triangles_reference(counts, indices)
    np.testing.assert_array_equal(triangles, expected_triangles)
    np.testing.assert_allclose(weights, expected_weights, rtol=1e-15)
    # Each polygon's shares add up to its n - 2 triangles' worth.
    assert np.isclose(weights.sum(), np.sum(np.asarray(counts) - 2))

    # Each vertex's fan: (next, previous) of every triangle at it, in triangle order.
    offsets, corners, fan_weights = triangle_fans(12, triangles, weights) if mesh == "duplicates" else \
        triangle_fans(int(np.max(indices)) + 1, triangles, weights)
    for v in range(len(offsets) - 1):
        at = [(t, list(tri).index(v)) for t, tri in enumerate(triangles.tolist()) if v in tri]
        expected = [(triangles[t][(r + 1) % 3], triangles[t][(r + 2) % 3]) for t, r in at]
        assert corners[offsets[v]:offsets[v + 1]].tolist() == [list(p) for p in expected]
        np.testing.assert_array_equal(fan_weights[offsets[v]:offsets[v + 1]], weights[[t for t, _ in at]])
