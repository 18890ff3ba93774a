"""Pass 2 (inside the solve): the iterate segment test standalone, through pw.Deformer, and the
"no colliders, no collision work" rule."""

import meshes
import numpy as np
import pytest
import warp as wp
from collision_scenes import box, convex_depth, grid_sheet, icosphere
from pyramid_warp.kernels import collision as collision_kernels
from pyramid_warp.kernels import collider_setup

import pyramid_warp as pw
from pyramid_warp.collision import (
    CapsuleCollider,
    CollisionPipeline,
    MeshCollider,
    SphereCollider,
)

THICKNESS = 0.01


def open_plate():
    """An open square plate [-1, 1]^2 in z = 0 (4 triangles around a centre point)."""
    points = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    return MeshCollider(np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]), points, thickness=THICKNESS)


# (x_prev, x_next, expected x_next after pass 2)
PLATE_CASES = [
    ([0.1, 0.2, 0.10], [0.15, 0.2, -0.10], [0.15, 0.2, THICKNESS]),  # crosses from the front
    ([0.3, -0.4, -0.1], [0.3, -0.4, 0.20], [0.3, -0.4, -THICKNESS]),  # crosses from the back: stays back
    ([0.2, 0.3, 0.10], [0.2, 0.3, 0.0], [0.2, 0.3, THICKNESS]),  # ends exactly on the face
    ([0.2, 0.5, 0.10], [0.2, 0.5, 0.004], [0.2, 0.5, THICKNESS]),  # ends inside the thickness
    ([-0.5, 0.5, -0.002], [-0.5, 0.5, -0.003], [-0.5, 0.5, -THICKNESS]),  # rests inside, back side
    ([0.4, 0.4, 0.5], [0.4, 0.4, 0.3], [0.4, 0.4, 0.3]),  # far: untouched
    ([1.5, 0.0, 0.1], [1.5, 0.0, -0.1], [1.5, 0.0, -0.1]),  # beside the plate: untouched
]


@pytest.mark.parametrize("vec", [wp.vec3f, wp.vec3d])
def test_pass2_resolves_iterate_segments_against_an_open_plate(vec):
    x_prev = np.array([c[0] for c in PLATE_CASES])
    x_next = np.array([c[1] for c in PLATE_CASES])
    expected = np.array([c[2] for c in PLATE_CASES])
    pipeline = CollisionPipeline([open_plate()], len(x_prev))
    pipeline.begin_frame(None, 0.0)
    prev_wp, next_wp = wp.array(x_prev, dtype=vec), wp.array(x_next, dtype=vec)
    pipeline.resolve_iterate(prev_wp, next_wp)
    out = next_wp.numpy()
    np.testing.assert_allclose(out, expected, atol=2e-7)
    # vertices that touch nothing keep their value bit for bit (float64 stays float64)
    np.testing.assert_array_equal(out[5:], x_next[5:].astype(out.dtype))
    report = pipeline.frame_report()
    assert report["pass2_resolved"] == 5 and report["pinched"] == 0
    assert report["max_penetration"] < 1e-3 * THICKNESS


def test_pass2_closed_box_pushes_out_along_the_crossed_face():
    vertices, faces = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    collider = MeshCollider(faces, vertices, thickness=THICKNESS)
    assert collider.closed
    x_prev = np.array([[0.1, 0.2, 0.9], [0.9, 0.0, 0.1], [0.1, 0.1, 0.6]])
    x_next = np.array([[0.1, 0.2, 0.3], [0.2, 0.0, 0.1], [0.1, 0.1, 0.505]])
    pipeline = CollisionPipeline([collider], 3)
    pipeline.begin_frame(None, 0.0)
    result = wp.array(x_next, dtype=wp.vec3)
    pipeline.resolve_iterate(wp.array(x_prev, dtype=wp.vec3), result)
    np.testing.assert_allclose(result.numpy(), [[0.1, 0.2, 0.51], [0.51, 0.0, 0.1], [0.1, 0.1, 0.51]], atol=1e-6)


def test_pass2_only_launches_one_kernel_and_never_reads_back(monkeypatch):
    """What lets the solver capture its loop in a CUDA graph: one launch, no host synchronisation."""
    pipeline = CollisionPipeline([open_plate(), SphereCollider([0.0, 0.0, 2.0], 0.5)], len(PLATE_CASES))
    pipeline.begin_frame(None, 0.0)
    x_prev = wp.array([c[0] for c in PLATE_CASES], dtype=wp.vec3)
    x_next = wp.array([c[1] for c in PLATE_CASES], dtype=wp.vec3)
    launched = []
    real_launch, real_relaunch = wp.launch, wp.Launch.launch
    monkeypatch.setattr(wp, "launch", lambda kernel, *a, **k: (launched.append(kernel.key), real_launch(kernel, *a, **k))[1])
    monkeypatch.setattr(wp.Launch, "launch", lambda self, *a, **k: (launched.append(self.kernel.key), real_relaunch(self, *a, **k))[1])

    def no_sync(self, *args, **kwargs):
        raise AssertionError("host read-back inside resolve_iterate")

    monkeypatch.setattr(wp.array, "numpy", no_sync)
    monkeypatch.setattr(wp, "synchronize", no_sync)
    monkeypatch.setattr(wp, "zeros", no_sync)
    monkeypatch.setattr(wp, "empty", no_sync)
    pipeline.resolve_iterate(x_prev, x_next)
    pipeline.resolve_iterate(x_prev, x_next)
    # the first call records the launch (wp.launch with record_cmd), every call launches it
    assert launched == ["pass2_resolve"] * 3


def sheet_and_sphere_frames(precision):
    """A 25 x 25 sheet pushed 0.3 deep by a descending sphere, through the Deformer with both passes."""
    sheet, counts, indices = grid_sheet(25, 2.0)
    vertices, faces = icosphere(0.4, 3)
    centers = {f: np.array([0.02, -0.03, 0.55 - 0.1 * f]) for f in range(6)}
    collider = MeshCollider(faces, lambda t: vertices + centers[int(t)], thickness=0.02)
    deformer = pw.Deformer(sheet, counts, indices, config=meshes.pyramid_config(iterations=20, precision=precision))
    pipeline = CollisionPipeline([collider], len(sheet))
    previous, outputs, reports = None, [], []
    for f in range(6):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        resolved = pipeline.resolve_input(previous, sheet)
        out = deformer.solve(resolved, contacts=pipeline)
        previous = out
        outputs.append(out)
        reports.append(pipeline.frame_report())
    return sheet, vertices, faces, centers, outputs, reports


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_deformer_with_both_passes_wraps_the_sheet_around_the_collider(precision):
    sheet, vertices, faces, centers, outputs, reports = sheet_and_sphere_frames(precision)
    for f, out in enumerate(outputs):
        assert np.isfinite(out).all()
        assert convex_depth(out, vertices + centers[f], faces).max() < -0.02 * (1.0 - 1e-3), f"frame {f}"
        assert reports[f]["max_penetration"] < 1e-3 * 0.02
    assert reports[-1]["pass2_resolved"] > 20  # the solver's iterates push into the sphere and get resolved
    final = outputs[-1]
    radial = np.linalg.norm(sheet[:, :2] - centers[5][:2], axis=1)
    # soft: the dent spreads a little beyond the contact disc (radius ~0.37) and fades out
    assert final[(radial > 0.45) & (radial < 0.55), 2].min() < -0.01
    assert np.abs(final[radial > 0.85] - sheet[radial > 0.85]).max() < 0.01
    assert final[:, 2].min() < -0.3


def test_without_colliders_the_deformer_launches_no_collision_kernel(monkeypatch):
    sheet, counts, indices = grid_sheet(6, 1.0)
    deformer = pw.Deformer(sheet, counts, indices, config=meshes.pyramid_config(iterations=5))
    modules = []
    real_launch = wp.launch
    monkeypatch.setattr(wp, "launch", lambda kernel, *a, **k: (modules.append(kernel.module.name), real_launch(kernel, *a, **k)))
    deformer.solve(sheet + [0.0, 0.0, 0.1])
    assert modules and not {collision_kernels.__name__, collider_setup.__name__} & set(modules)
    with pytest.raises(ValueError, match="at least one collider"):
        CollisionPipeline([], len(sheet))


def test_bvhs_are_built_only_for_mesh_colliders_and_a_second_one_only_when_they_move(monkeypatch):
    built = []
    real_mesh = wp.Mesh

    def counting_mesh(*args, **kwargs):
        built.append(kwargs["points"].shape[0])
        return real_mesh(*args, **kwargs)

    monkeypatch.setattr(wp, "Mesh", counting_mesh)
    sheet, _, _ = grid_sheet(5, 1.0)
    analytic = CollisionPipeline([SphereCollider([0.0, 0.0, 0.0], 0.2), CapsuleCollider([[0, 0, 0], [1, 0, 0]], 0.1)], len(sheet))
    for f in range(3):
        analytic.begin_frame(None if f == 0 else f - 1, f)
        analytic.resolve_input(None, sheet)
    assert built == []

    vertices, faces = icosphere(0.2, 1)
    still = MeshCollider(faces, vertices + [0.0, 0.0, 1.0])
    moving = MeshCollider(faces, lambda t: vertices + [0.0, 0.0, 0.5 - 0.1 * t])
    pipeline = CollisionPipeline([still, moving], len(sheet))
    assert built == [len(vertices)] * 2
    previous = None
    for f in range(3):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        previous = pipeline.resolve_input(previous, sheet).numpy()
    assert built == [len(vertices)] * 3  # one more, for the moving collider's substep starts


def test_convexity_is_measured_per_pose_and_only_for_closed_one_piece_meshes():
    vertices, faces = box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    dented = vertices.copy()
    corner = int(np.argmax(dented.sum(axis=1)))  # (0.5, 0.5, 0.5)
    # the corner sinks into the box over the frame: convex at s = 0, concave from s = 1/2 on
    sink = lambda t: dented - np.where(np.arange(len(dented))[:, None] == corner, 0.4 * t, 0.0)  # noqa: E731
    two_v = np.concatenate([vertices, vertices + 3.0])
    two_f = np.concatenate([faces, faces + len(vertices)])
    colliders = [
        MeshCollider(faces, vertices, thickness=THICKNESS),
        MeshCollider(faces, sink, thickness=THICKNESS),
        MeshCollider(two_f, two_v, thickness=THICKNESS),  # closed, two pieces: not convex
        open_plate(),
    ]
    assert colliders[2].closed and colliders[2].convexity_edges is None and colliders[3].convexity_edges is None
    assert colliders[0].convexity_edges.shape == (18, 4)  # every edge of 12 triangles once
    pipeline = CollisionPipeline(colliders, 4, substeps=2)
    pipeline.begin_frame(0.0, 1.0)
    concavity = pipeline.state.mesh_concavity.numpy().reshape(4, 3)  # rows: colliders, columns: s = 0, 1/2, 1
    assert np.all(np.abs(concavity[0]) < 1e-6)
    assert abs(concavity[1, 0]) < 1e-6 and concavity[1, 1] > 0.05 and concavity[1, 2] > 0.1
    assert np.all(concavity[2:] == collision_kernels_unknown())


def collision_kernels_unknown():
    from pyramid_warp.collision import CONCAVITY_UNKNOWN

    return np.float32(CONCAVITY_UNKNOWN)


def pressed_sheet(collider, frames):
    """A 25 x 25 sheet under ``collider``, the same input every frame, through the Deformer and
    both collision passes: each frame's result and collision report."""
    sheet, counts, indices = grid_sheet(25, 2.0)
    deformer = pw.Deformer(sheet, counts, indices, config=meshes.pyramid_config(iterations=20))
    pipeline = CollisionPipeline([collider], len(sheet))
    previous, outputs, reports = None, [], []
    for f in range(frames):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        out = deformer.solve(pipeline.resolve_input(previous, sheet), contacts=pipeline)
        previous = out
        outputs.append(out)
        reports.append(pipeline.frame_report())
    return outputs, reports


def sheet_under_static_sphere(convex, frames=3):
    """The sheet of :func:`pressed_sheet` pressed by a still icosphere: after the first frame
    nothing moves near the collider."""
    vertices, faces = icosphere(0.4, 3)
    center = np.array([0.02, -0.03, 0.25])
    collider = MeshCollider(faces, vertices + center, thickness=0.02)
    if not convex:
        object.__setattr__(collider, "convexity_edges", None)  # take the BVH-query path everywhere
    return (vertices + center, faces, *pressed_sheet(collider, frames))


def test_cached_faces_of_a_convex_collider_skip_queries_with_the_queried_result():
    vertices, faces, cached, cached_reports = sheet_under_static_sphere(convex=True)
    _, _, queried, queried_reports = sheet_under_static_sphere(convex=False)
    for f in range(3):
        # the cached face gives the same contacts the BVH queries give
        np.testing.assert_allclose(cached[f], queried[f], atol=1e-5)
        assert abs(cached_reports[f]["pass2_resolved"] - queried_reports[f]["pass2_resolved"]) <= 2
        assert convex_depth(cached[f], vertices, faces).max() < -0.02 * (1.0 - 1e-3), f"frame {f}"
        assert cached_reports[f]["max_penetration"] < 1e-3 * 0.02
    assert cached_reports[0]["pass2_resolved"] > 20
    # Queries: the first frame finds the faces; once nothing moves near the collider, almost
    # every vertex step is decided by its cached face.
    assert queried_reports[2]["queries"] > 5000
    assert cached_reports[0]["queries"] < 0.5 * queried_reports[0]["queries"]
    assert cached_reports[2]["queries"] < 0.05 * queried_reports[2]["queries"]


def sheet_under_sliding_sphere(decide, frames=5):
    """The sheet of :func:`pressed_sheet` pressed by an icosphere that slides along x by a fifth of
    its radius a frame, so the vertices it touches slide across its faces.  ``decide``: "queries"
    (every step by BVH queries), "cached face" (a convex collider's cached face only) or
    "neighbours" (the cached face, then the faces across its edges)."""
    vertices, faces = icosphere(0.4, 3)
    center = np.array([-0.2, -0.03, 0.25])
    collider = MeshCollider(faces, lambda t: vertices + center + [0.08 * t, 0.0, 0.0], thickness=0.02)
    if decide == "queries":
        object.__setattr__(collider, "convexity_edges", None)
    if decide != "neighbours":
        object.__setattr__(collider, "face_neighbors", None)
    spheres = [vertices + center + [0.08 * f, 0.0, 0.0] for f in range(frames)]
    return (spheres, faces, *pressed_sheet(collider, frames))


def test_the_faces_next_to_a_convex_colliders_cached_face_decide_a_sliding_contact_as_the_queries_do():
    spheres, faces, near, near_reports = sheet_under_sliding_sphere("neighbours")
    _, _, cached, cached_reports = sheet_under_sliding_sphere("cached face")
    _, _, queried, queried_reports = sheet_under_sliding_sphere("queries")
    for f in range(len(spheres)):
        np.testing.assert_allclose(near[f], queried[f], atol=1e-5)
        assert abs(near_reports[f]["pass2_resolved"] - queried_reports[f]["pass2_resolved"]) <= 2
        assert convex_depth(near[f], spheres[f], faces).max() < -0.02 * (1.0 - 1e-3), f"frame {f}"
        assert near_reports[f]["max_penetration"] < 1e-3 * 0.02
    assert min(r["pass2_resolved"] for r in near_reports) > 20
    # While the sphere slides, the cached face alone leaves steps to the BVH that its neighbours decide.
    sliding = range(1, len(spheres))
    queries = {name: sum(reports[f]["queries"] for f in sliding)
               for name, reports in (("queried", queried_reports), ("cached", cached_reports), ("near", near_reports))}
    assert queries["cached"] < 0.2 * queries["queried"]
    assert queries["near"] < 0.75 * queries["cached"]  # measured: 0.57


def test_frames_read_nothing_back_and_allocate_nothing_after_the_first(monkeypatch):
    """begin_frame + pass 1 + 20 pass-2 calls: no device read-back, no synchronisation and no array
    allocation once the first frame has run, and the same launches every frame; only frame_report
    reads back (its three counters)."""
    sheet, _, _ = grid_sheet(9, 1.0)
    vertices, faces = icosphere(0.3, 2)
    colliders = [
        MeshCollider(faces, lambda t: vertices + [0.0, 0.0, 0.4 - 0.1 * t], thickness=0.01),
        MeshCollider(faces, vertices + [2.0, 0.0, 0.0], thickness=0.01),  # still: no per-frame work
        CapsuleCollider(lambda t: [[-0.5, 0.3, 0.2 - 0.1 * t], [0.5, 0.3, 0.2 - 0.1 * t]], 0.1),
    ]
    pipeline = CollisionPipeline(colliders, len(sheet))
    events = []
    real = {name: getattr(wp, name) for name in ("launch", "synchronize", "synchronize_device", "zeros", "empty", "full", "clone")}
    for name, fn in real.items():
        monkeypatch.setattr(wp, name, lambda *a, _n=name, _f=fn, **k: (events.append(_n), _f(*a, **k))[1])
    real_relaunch, real_numpy, real_init = wp.Launch.launch, wp.array.numpy, wp.array.__init__
    monkeypatch.setattr(wp.Launch, "launch", lambda self, *a, **k: (events.append("launch"), real_relaunch(self, *a, **k))[1])
    monkeypatch.setattr(wp.array, "numpy", lambda self, *a, **k: (events.append("numpy"), real_numpy(self, *a, **k))[1])
    monkeypatch.setattr(wp.array, "__init__", lambda self, *a, **k: (events.append("array"), real_init(self, *a, **k))[1])

    x = wp.zeros(len(sheet), dtype=wp.vec3)
    previous, per_frame, reports = None, [], []
    for f in range(4):
        events.clear()
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        resolved = pipeline.resolve_input(previous, sheet)
        for _ in range(20):
            pipeline.resolve_iterate(x, resolved)
        per_frame.append(list(events))
        events.clear()
        reports.append(pipeline.frame_report())
        assert events.count("numpy") == 3  # the report: its counts, deepest penetration, candidate count
        previous = resolved
    assert "array" in per_frame[1]  # the first move builds the moving mesh's second BVH
    for f in (2, 3):
        assert not {"numpy", "synchronize", "synchronize_device", "array", "zeros", "empty", "full", "clone"} & set(per_frame[f])
    assert per_frame[3] == per_frame[2]  # the same launches each frame
    # per moving frame: 3 mesh measurements + concavity, 1 capsule pose, 1 reset, pass 2's pose, broad phase,
    # 4 substeps, 6 BVH poses of the moving mesh (the main BVH at the current pose in begin_frame, because
    # pass 2 must find it there even without pass 1; then both BVHs for the first substep's start and end
    # and one per later substep), its faces' boxes swept over each substep, 20 pass-2 launches; nothing
    # for the still mesh
    assert per_frame[2].count("launch") == 4 + 1 + 1 + 1 + 1 + 4 + 6 + 4 + 20
    assert reports[-1]["pass1_resolved"] > 0
