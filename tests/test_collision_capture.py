"""Captured vertices at the default friction (0): a collider that crosses the skin's input keeps
every vertex it met ahead of it on every later frame, through pass 1 and the solve (pass 2), while
skin whose input lies on its own side of a collider still slides over it freely.  Checked against
independent inside tests and exact answers computed here (numpy only)."""

import functools

import numpy as np
import pytest
from collision_scenes import capsule_depth, closed_body, grid_sheet, tube
from test_collision_continuous import (
    RADIUS,
    THICKNESS,
    TRAVEL,
    center_path,
    crossing_entry,
    make_collider,
    run,
)

import pyramid_warp as pw
from pyramid_warp.collision import CapsuleCollider, CollisionPipeline, SphereCollider

HOLD = 6  # frames the collider holds still after crossing in frame 1
KINDS = ["sphere", "capsule", "cube", "mesh_transform", "mesh_points"]


def skin_mesh(kind):
    if kind == "sheet":
        return grid_sheet(15, 3.0)
    if kind == "tube":  # along x, radius 1: the collider goes through both walls
        return tube(rings=9, segments=16, radius=1.0, length=2.0)
    return closed_body(1.6, 2)  # the collider ends inside it


def skin_pipeline(colliders, skin_kind, substeps=4):
    """The pipeline as the product builds it: told the skin's faces."""
    points, counts, indices = skin_mesh(skin_kind)
    return CollisionPipeline(colliders, len(points), substeps=substeps, face_vertex_counts=counts,
                             face_vertex_indices=indices)


def solve_frames(pipeline, deformer, skin, frames):
    """The product's frame loop: pass 1 from the previous output to the input, then the solve with
    pass 2 after every iteration."""
    previous, results = None, []
    for f in range(frames):
        pipeline.begin_frame(None if f == 0 else f - 1, f)
        resolved = pipeline.resolve_input(previous, skin)
        previous = deformer.solve(resolved, contacts=pipeline)
        results.append(previous)
    return results


@functools.lru_cache(maxsize=None)
def bound_deformer(skin_kind):
    """The skin's Deformer at the defaults, bound once per skin: a quasi-static solve keeps nothing
    from one solve to the next but the Chebyshev rho measured for its weights, which every case
    here shares, so a case solves as it would on a deformer of its own."""
    return pw.Deformer(*skin_mesh(skin_kind))


def met_vertices(kind, skin_kind, direction):
    """Vertices whose straight path in the collider's frame enters it more than a thickness deep
    (the others only graze it and may slide off its side), and where they enter it."""
    entry = crossing_entry(kind, skin_kind, direction)
    return ~np.isnan(entry[:, 0]), entry


@pytest.mark.parametrize("substeps", [1, 4, 16, 64])
@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize("skin_kind", ["sheet", "tube", "body"])
@pytest.mark.parametrize("kind", KINDS)
def test_frictionless_collider_crossing_the_input_keeps_every_met_vertex_ahead(kind, skin_kind, direction, substeps):
    skin = skin_mesh(skin_kind)[0]
    d, center = center_path(skin_kind, direction)
    collider, depth = make_collider(kind, center, friction=0.0)
    met, entry = met_vertices(kind, skin_kind, direction)
    assert met.sum() >= (1 if skin_kind == "body" else 3)
    frames = 2 + HOLD

    # Pass 1 alone: a captured vertex is held where it met the collider, which is the exact answer
    # of sticky friction (what test_collision_continuous checks with friction 10): on the surface
    # plus the thickness, at the entry point, for those it met face-on.
    pass1, reports = run(skin_pipeline([collider], skin_kind, substeps), skin, frames)
    lateral = lambda v: v - np.outer(v @ d, d)  # noqa: E731
    facing = met & (np.linalg.norm(lateral(entry), axis=1) < 0.6 * RADIUS)
    for f in range(1, frames):
        rel = pass1[f] - center(f)
        assert np.all(rel[met] @ d > 0.0), f"pass 1, frame {f}: a met vertex is behind the collider"
        np.testing.assert_allclose(depth(pass1[f][facing], f), -THICKNESS, atol=0.5 * THICKNESS)
        np.testing.assert_allclose(lateral(rel[facing]), lateral(entry[facing]), atol=1.5 * THICKNESS)
    assert all(r["pinched"] == 0 for r in reports)

    # Through the solve (the shape term pulls the met vertices back toward the input behind the
    # collider; frictionless pass 2 would let them slide round it): still ahead, nothing inside.
    # (Pass 2 puts a vertex a thickness from the nearest point of a faceted collider; near one of
    # its corners the distance to the nearest face plane, which ``depth`` measures, is a little
    # less: the layer is checked to 10 % of the thickness.)
    pipeline = skin_pipeline([collider], skin_kind, substeps)
    for f, out in enumerate(solve_frames(pipeline, bound_deformer(skin_kind), skin, frames)):
        assert np.isfinite(out).all()
        assert depth(out, f).max() < -0.9 * THICKNESS, f"frame {f}: a vertex is inside"
        if f > 0:
            ahead = (out - center(f))[met] @ d
            assert ahead.min() > 0.0, f"frame {f}: met vertex {np.flatnonzero(met)[ahead.argmin()]} is behind"


@pytest.mark.parametrize("away", ["back", "sideways"])
def test_a_captured_vertex_is_released_once_its_input_is_reachable(away):
    # The ball crosses the sheet in frame 1, holds still, then is taken back where it came from,
    # or far to the side, in frame 5: the vertices it carried go back to their inputs (nothing
    # stays held by a collider that no longer lies between them and their inputs).
    skin = skin_mesh("sheet")[0]
    gone = [0.0, 0.0, -TRAVEL] if away == "back" else [20.0, 0.0, 0.5 * TRAVEL]
    path = lambda t: np.array(gone if t >= 5 else [0.0, 0.0, -TRAVEL if t == 0 else 0.5 * TRAVEL])  # noqa: E731
    collider = make_collider("sphere", path, friction=0.0)[0]
    results, _ = run(skin_pipeline([collider], "sheet"), skin, 7)
    assert (np.abs(results[4][:, 2]) > 1.0).sum() >= 3  # carried until frame 4
    for f in (5, 6):
        np.testing.assert_allclose(results[f], skin, atol=1e-5)


def exact_sphere_push(points, center, radius):
    """Frictionless answer of a still sphere pressing into points on their own side: each point
    inside the offset sphere goes to its nearest point on it (no path, no history)."""
    rel = points - center
    dist = np.linalg.norm(rel, axis=1)
    out = points.copy()
    inside = dist < radius
    out[inside] = center + rel[inside] * (radius / dist[inside])[:, None]
    return out, inside


def pressed_sheet_run(substeps, friction):
    sheet, counts, indices = grid_sheet(41, 3.0)
    radius, depth_in = 0.5, 0.15
    center = lambda t: np.array([-0.8 + 0.1 * t, 0.0, radius - depth_in])  # noqa: E731
    collider = SphereCollider(center, radius, thickness=THICKNESS, friction_static=friction, friction_kinetic=friction)
    pipeline = CollisionPipeline([collider], len(sheet), substeps=substeps, face_vertex_counts=counts,
                                 face_vertex_indices=indices)
    results, _ = run(pipeline, sheet, 17)
    return sheet, center, radius + THICKNESS, results


@pytest.mark.parametrize("substeps", [1, 4])
def test_a_ball_pressed_into_a_sheet_and_moved_along_it_slides_frictionless(substeps):
    # The sheet's input lies inside the ball by at most 0.15, on its own side (the ball's centre is
    # above the sheet): nothing is captured, so every pressed vertex slides toward where its
    # input's nearest point on the ball puts it, within the lag of stepping toward it (pass 1's
    # frictionless steps end on a tangent plane: 0.06 at 1 substep, 0.02 at 4, with the ball 0.1 a
    # frame), and every vertex the ball has passed is back on its input.  A held vertex would be
    # dragged along with the ball: with sticky friction the same run lags by over 0.1.
    lag = {1: 0.065, 4: 0.022}[substeps]
    for friction, dragged in ((0.0, False), (10.0, True)):
        sheet, center, offset, results = pressed_sheet_run(substeps, friction)
        pressed_total, worst = 0, 0.0
        for f, out in enumerate(results):
            expected, pressed = exact_sphere_push(sheet, center(f), offset)
            pressed_total += pressed.sum()
            assert np.linalg.norm(out - center(f), axis=1).min() > offset * (1.0 - 1e-4), f"frame {f}"
            worst = max(worst, np.abs(out[pressed] - expected[pressed]).max(initial=0.0))
            passed = sheet[:, 0] < center(f)[0] - offset - 0.1
            if not dragged:
                np.testing.assert_allclose(out[passed], sheet[passed], atol=1e-5)
        assert pressed_total > 200
        assert (worst > 0.1) if dragged else (worst < lag), (friction, worst)


@pytest.mark.parametrize("through_solver", [False, True])
def test_a_tube_sliding_along_a_capsule_inside_it_is_not_dragged(through_solver):
    # A capsule of radius 1.1 inside a tube of radius 1 (the tube's input lies 0.1 inside it, on
    # its own side) slides 0.25 a frame along the tube's axis: frictionless, the wall is pushed out
    # radially to 1.1 + thickness and never carried along x.
    skin, counts, indices = tube(rings=25, segments=16, radius=1.0, length=6.0)
    half, radius = 1.0, 1.1
    axis = lambda t: np.array([[-half - 1.5 + 0.25 * t, 0.0, 0.0], [half - 1.5 + 0.25 * t, 0.0, 0.0]])  # noqa: E731
    collider = CapsuleCollider(axis, radius, thickness=THICKNESS)
    frames = 13
    pipeline = CollisionPipeline([collider], len(skin), face_vertex_counts=counts, face_vertex_indices=indices)
    if through_solver:
        results = solve_frames(pipeline, pw.Deformer(skin, counts, indices), skin, frames)
    else:
        results, _ = run(pipeline, skin, frames)
    for f, out in enumerate(results):
        a, b = axis(f)
        assert capsule_depth(out, a, b, radius).max() < -THICKNESS * (1.0 - 1e-3), f"frame {f}"
        # the vertices along the capsule's straight part, clear of its round ends
        along = (skin[:, 0] > a[0] + 0.1) & (skin[:, 0] < b[0] - 0.1)
        assert along.sum() >= 16
        tolerance = 2.0 * THICKNESS if through_solver else 1e-4
        np.testing.assert_allclose(out[along, 0], skin[along, 0], atol=tolerance)
        np.testing.assert_allclose(np.hypot(out[along, 1], out[along, 2]), radius + THICKNESS, atol=tolerance)


@pytest.mark.cuda
@pytest.mark.parametrize("kind", ["sphere", "mesh_points"])
def test_capture_on_cuda_matches_the_cpu_through_the_solve(kind):
    # Pass 1's capture decision, the hold and the horizon in a pass 2 replayed from the solver's
    # CUDA graph: the CUDA run keeps every met vertex ahead and agrees with the CPU run.
    # The CPU run comes from cross_device (recorded on a CPU machine where Warp has no CPU compiler).
    from cross_device import CASES, cpu_result

    d, center = center_path("sheet", 1)
    met, _ = met_vertices(kind, "sheet", 1)
    name = f"collision/capture-{kind}"
    cpu, cuda = cpu_result(name)["outputs"], CASES[name]("cuda:0")["outputs"]
    assert len(cpu) == len(cuda) == 2 + HOLD
    for f, (a, b) in enumerate(zip(cpu, cuda)):
        assert np.abs(a - b).max() <= 0.5 * THICKNESS, f"frame {f}"
        if f > 0:
            assert ((b - center(f))[met] @ d).min() > 0.0, f"frame {f}"
