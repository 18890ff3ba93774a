"""The tangential rule of a contact: what a resolved vertex does along the collider's surface.

It slides, with position-based Coulomb friction, unless the collider has *captured* it: a vertex
whose target lies in the collider's shadow would slide round the collider's silhouette and let it
pass through the skin, so it is held where it met the collider instead (sticking, whatever the
friction) and its steps are kept ahead of the collider's horizon.  ``captures`` decides that once
per vertex, collider and frame; ``contact_tangential`` applies the rule to one contact.
"""

import warp as wp

from .collision_types import (
    CapsuleColliders,
    ColliderTransforms,
    CollisionRecords,
    MeshColliders,
    capsule_pose,
    capsule_shape_at,
    collider_settings,
    mesh_pose,
    to_local,
    to_world,
)
from .narrow_phase import capsule_entry


@wp.func
def apply_friction(q: wp.vec3, p: wp.vec3, anchor: wp.vec3, n: wp.vec3, mu_static: float, mu_kinetic: float):
    """Position-based Coulomb friction (Bender, Mueller, Macklin 2015) on the resolved point q.

    The tangential move relative to the surface (from the anchor) is removed while it stays below
    mu_static times the normal correction (static), else shortened by mu_kinetic times it."""
    depth = wp.dot(q - p, n)
    if depth <= 0.0:
        return q
    relative = q - anchor
    tangential = relative - n * wp.dot(n, relative)
    slip = wp.length(tangential)
    if slip <= 0.0:
        return q
    if slip < mu_static * depth:
        return q - tangential
    return q - tangential * wp.min(mu_kinetic * depth / slip, 1.0)


@wp.func
def hold_at_anchor(q: wp.vec3, anchor: wp.vec3, n: wp.vec3):
    """q with its tangential move relative to the surface (from the anchor) removed: a captured
    vertex stays where it met the collider, free only along the contact normal."""
    return anchor + n * wp.dot(n, q - anchor)


@wp.func
def shadow_chord_captures(t0: float, t1: float):
    """Whether a target at parameter 0 of a line meeting a collider over [t0, t1] (parameters grow
    toward the vertex's side) is captured: the chord's middle lies on the vertex's side of it,
    i.e. the target is beyond the collider or inside it past its middle."""
    return int(t1 > 0.0 and t0 + t1 > 0.0)


@wp.func
def collider_middle(meshes: MeshColliders, transforms: ColliderTransforms, c: int, s: float):
    """(the middle of collider c at frame parameter s, world: a capsule's centre, the centre of a
    mesh's bounds carried by its transform or translation; 1 if it is known there: a mesh whose
    points deform is known only at the frame's end)."""
    if c >= meshes.count:
        return capsule_pose(transforms, c - meshes.count, s).position, 1
    middle = 0.5 * (meshes.lower[c] + meshes.upper[c])
    if transforms.mesh_rigid[c] != 0:
        return to_world(mesh_pose(transforms, c, s), to_local(mesh_pose(transforms, c, 1.0), middle)), 1
    shift = meshes.translation[c]
    if meshes.motion[c] > 0.0 and shift[3] > 0.0:
        return middle - wp.vec3(shift[0], shift[1], shift[2]) * (1.0 - s), 1
    return middle, int(meshes.motion[c] <= 0.0 or s == 1.0)


@wp.func
def went_through_input(meshes: MeshColliders, transforms: ColliderTransforms, c: int, b: wp.vec3, normal: wp.vec3,
                       s_end: float):
    """Whether collider c went through the skin at the input b over the frame: its middle lies on one
    side of the input's surface (the plane through b across ``normal``, world) at the frame's start
    and on the other at s_end.  A collider pressing into the skin short of its middle, or ploughing
    along it however fast, keeps its middle on the skin's outside.  Without a normal (zero) or a
    middle known at both poses it says yes."""
    if wp.length_sq(normal) == 0.0:
        return int(1)
    start, start_known = collider_middle(meshes, transforms, c, 0.0)
    end, end_known = collider_middle(meshes, transforms, c, s_end)
    if start_known == 0 or end_known == 0:
        return int(1)
    return int(wp.dot(start - b, normal) * wp.dot(end - b, normal) < 0.0)


@wp.func
def captures(meshes: MeshColliders, capsules: CapsuleColliders, transforms: ColliderTransforms, c: int, a: wp.vec3,
             b: wp.vec3, normal: wp.vec3, s: float, s_end: float, pushed: wp.vec3):
    """Whether collider c *captures* a vertex in contact with it at ``a`` (world, at the pose s of
    the contact, within the thickness layer) whose target is ``b`` (world).  Returns (1 if
    captured, the direction it is held along, in the collider's local space).

    The vertex is captured when the target lies in the collider's shadow along the direction the
    collider pushes it: the line through b along that direction passes more than a thickness deep
    through the collider and b lies beyond it or inside it past the chord's middle (closed
    colliders only: an open one has no inside, and the history keeps a vertex on its side of the
    sheet, round whose edge it may go).  The direction is ``pushed``
    for a vertex captured before (stored in the collider's local space, so it turns with the collider),
    else the one from b to a.  A vertex not captured before is captured only where the collider went
    through the skin at b in this frame (``went_through_input``, from the input's surface normal
    ``normal``, world; zero: unknown).

    Frictionless, such a vertex would slide over the surface toward the face nearest to b, that is
    round the collider's silhouette and out on its far side: the collider would pass through the
    skin, which a connected skin cannot let it do.  A target inside and short of the middle (a
    collider pressing into the input), on the vertex's side, or beside the collider (it has moved
    away from the input; a path that clips its edge) is not captured: sliding then takes the
    vertex to where its input wants it.  Tested at the pose s_end where b is the target (the
    frame's end, or a dynamics substep's), so that the decision does not depend on how the frame
    is cut into substeps (a fast collider crossing the input within a
    frame captures from its first contact).  A collider whose points deform is decided only at a
    step ending at s_end (its BVH holds no other pose; earlier steps slide); one whose points
    translate is exact (b is taken back by the rest of the translation)."""
    none = wp.vec3(0.0)
    if wp.length_sq(pushed) == 0.0 and went_through_input(meshes, transforms, c, b, normal, s_end) == 0:
        return 0, none
    if c < meshes.count:
        if meshes.closed[c] == 0:
            return 0, none  # (no inside: the history keeps the vertex on its side of the sheet)
        pose = mesh_pose(transforms, c, s)
        pose_end = mesh_pose(transforms, c, s_end)
        a_local = to_local(pose, a)
        b_local = to_local(pose_end, b)
        shift = meshes.translation[c]
        if shift[3] > 0.0:
            b_local = b_local - wp.vec3(shift[0], shift[1], shift[2]) * (s_end - s)
        thickness = meshes.thickness[c] / pose_end.scale
        u = pushed
        if wp.length_sq(u) == 0.0:
            toward = a_local - b_local
            if wp.length(toward) <= thickness:
                return 0, none
            u = wp.normalize(toward)
        mesh = meshes.ids[c]
        reach = 2.0 * meshes.depth_reach[c] / pose_end.scale + wp.length(a_local - b_local)
        # (up to 3 BVH queries; the caller counts 2: the third only for a vertex found captured)
        first = wp.mesh_query_ray(mesh, b_local, u, reach)
        if not first.result:
            return 0, none
        t0 = float(0.0)
        t1 = float(0.0)
        if wp.dot(u, first.normal) < 0.0:  # b outside: the chord starts at this front face
            t0 = first.t
            inner = t0 + 0.5 * thickness
            out = wp.mesh_query_ray(mesh, b_local + inner * u, u, reach)
            t1 = reach
            if out.result:
                t1 = inner + out.t
        else:  # b inside: it leaves toward the vertex at t1, away from it at -t0
            t1 = first.t
            # (only a far side nearer than t1 can capture: a short ray where b is shallow)
            back = wp.mesh_query_ray(mesh, b_local, -u, t1)
            if not back.result:
                return 0, none
            t0 = -back.t
        if t1 - t0 <= thickness or shadow_chord_captures(t0, t1) == 0:
            return 0, none
        # How deep the line goes: the chord's middle is its deepest point on a convex collider.
        deepest = wp.mesh_query_point_no_sign(mesh, b_local + 0.5 * (t0 + t1) * u, thickness)
        if deepest.result:
            return 0, none
        return 1, u
    k = c - meshes.count
    pose = capsule_pose(transforms, k, s)
    pose_end = capsule_pose(transforms, k, s_end)
    half, radius = capsule_shape_at(transforms, k, s_end)
    radius = radius - capsules.thickness[k]  # (more than a thickness deep)
    a_local = to_local(pose, a)
    b_local = to_local(pose_end, b)
    u = pushed
    if wp.length_sq(u) == 0.0:
        toward = a_local - b_local
        if wp.length(toward) <= 0.0:
            return 0, none
        u = wp.normalize(toward)
    if radius <= 0.0:
        return 0, none
    top = wp.vec3(0.0, 0.0, half)
    far = wp.length(b_local) + half + radius + 1.0  # beyond the capsule on either side of b
    span = 2.0 * far
    enter = capsule_entry(b_local - far * u, span * u, -top, top, radius)
    if enter < 0.0:
        return 0, none
    leave = capsule_entry(b_local + far * u, -span * u, -top, top, radius)
    if shadow_chord_captures(enter * span - far, far - leave * span) == 0:
        return 0, none
    return 1, u


@wp.func
def posed_at(meshes: MeshColliders, transforms: ColliderTransforms, c: int, s: float, s_other: float):
    """1 if collider c's pose at s_other is known during a step ending at s: a capsule or a rigid
    mesh (its transform), a mesh whose points translate (by the frame's translation) or stand
    still, or any mesh when s_other is s.  A mesh whose points deform is in a BVH only at the
    step's pose."""
    if c >= meshes.count or transforms.mesh_rigid[c] != 0 or s == s_other:
        return 1
    return int(meshes.motion[c] <= 0.0 or meshes.translation[c][3] > 0.0)


@wp.func
def keep_ahead(meshes: MeshColliders, capsules: CapsuleColliders, transforms: ColliderTransforms, c: int, x: wp.vec3,
               p: wp.vec3, s: float, pushed: wp.vec3):
    """The end p of a step from x, kept at least a thickness ahead of the *horizon* of collider c
    (at its pose s) for a vertex it captured along ``pushed`` (its local space): the plane through the
    collider's middle (a capsule's centre; the centre of a mesh's bounds) across that direction.
    Holding a captured vertex where it touches does not stop the solve from lifting it off and
    walking it round the collider's side; the horizon does, wherever it is.  The step is cut short
    rather than its end moved across it (which could take the end into or through the collider),
    and a step that starts behind the horizon (the vertex went round an end of the collider) is
    left alone.  (A mesh whose points deform has its horizon at the frame's end pose only: only
    steps ending there are kept.)"""
    if posed_at(meshes, transforms, c, s, 1.0) == 0:
        return p
    if c < meshes.count:
        pose = mesh_pose(transforms, c, s)
        pose_end = mesh_pose(transforms, c, 1.0)
        middle = to_world(pose, to_local(pose_end, 0.5 * (meshes.lower[c] + meshes.upper[c])))
        shift = meshes.translation[c]
        if transforms.mesh_rigid[c] == 0 and shift[3] > 0.0:
            middle = middle - wp.vec3(shift[0], shift[1], shift[2]) * (1.0 - s)
        u = wp.quat_rotate(pose.rotation, pushed)
        margin = meshes.thickness[c]
    else:
        pose = capsule_pose(transforms, c - meshes.count, s)
        middle = pose.position
        u = wp.quat_rotate(pose.rotation, pushed)
        margin = capsules.thickness[c - meshes.count]
    ahead = wp.dot(p - middle, u)
    start = wp.dot(x - middle, u)
    if ahead < margin and start > 0.0:
        # Cut the step where it comes within the margin of the horizon (at once if it starts
        # there): the end stays on the step, which the narrow phase then tests as usual.
        return x + wp.clamp((start - margin) / (start - ahead), 0.0, 1.0) * (p - x)
    return p


@wp.func
def held_by_any(records: CollisionRecords, row: int, count: int):
    """1 if one of the ``count`` colliders captured the vertex whose first record row is ``row``."""
    for c in range(count):
        if records.captured[row + c] > 0:
            return 1
    return 0


@wp.func
def contact_tangential(
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    transforms: ColliderTransforms,
    c: int,
    q: wp.vec3,
    p: wp.vec3,
    anchor: wp.vec3,
    n: wp.vec3,
    s: float,
    friction: int,
    target: wp.vec3,
    target_normal: wp.vec3,
    capture_s: float,
    records: CollisionRecords,
    row: int,
):
    """The tangential rule of a contact with collider c (resolved point q on the contact's offset
    plane, wanted end p): a captured vertex is held at its anchor, any other one slides, with the
    collider's friction where ``friction`` is on.

    ``records.captured[row]`` (the vertex's record row for collider c): 1 captured, 0 not, -1 not
    decided yet this frame.  Pass 1 (``capture_s`` >= 0: the pose where ``target`` is the target)
    decides it at the vertex's first contact with the collider in the frame, and keeps it for the
    frame's later substeps (the decision is taken against that end pose, so later substeps would
    only repeat it, at two ray queries each); pass 2 (``capture_s`` < 0) reads it.
    ``records.capture_direction[row]``: the direction a captured vertex is held along (zero: none),
    kept across transforms.  Returns (point, BVH queries made)."""
    held = records.captured[row]
    queries = int(0)
    if capture_s >= 0.0 and held < 0 and posed_at(meshes, transforms, c, s, capture_s) != 0:
        held, direction = captures(meshes, capsules, transforms, c, anchor, target, target_normal, s, capture_s,
                                   records.capture_direction[row])
        records.captured[row] = held
        records.capture_direction[row] = direction
        if c < meshes.count:
            queries = 2
    if held > 0:
        return hold_at_anchor(q, anchor, n), queries
    if friction != 0:
        settings = collider_settings(meshes, capsules, c)
        return apply_friction(q, p, anchor, n, settings[1], settings[2]), queries
    return q, queries
