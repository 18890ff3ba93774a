"""Collision passes: a skin vertex's step against every collider in range, and the kernels of
pass 1 (the input, substepped, with friction) and pass 2 (every solver iteration's move).

One thread per skin vertex; every kernel writes only its own vertex (the broad phase also appends
to a candidate list through one atomic counter), so the per-vertex results do not depend on the
order in which threads run.  Pass 2 is the same code as pass 1 with still colliders.

``resolve_step`` is the dispatch: it finds the colliders in range of a step, takes the step into
each one's local space for the narrow phase, applies the contact's tangential rule and repeats over the
colliders until none moves the point.  The pieces it puts together live apart:

- ``collision_types``: the collider tables, the per-vertex records, history and contact structs,
  poses;
- ``narrow_phase``: one step against one collider in its local space (``ccd`` for a mesh moved by
  its points);
- ``friction``: friction and capture, what a contact does along the surface;
- ``collider_setup``: the per-frame set-up of the tables (transforms, bounds, motion, concavity).
"""

from typing import Any

import warp as wp

from .collision_types import (
    CapsuleColliders,
    ColliderTransforms,
    CollisionRecords,
    History,
    MeshColliders,
    capsule_pose,
    capsule_shape_at,
    collider_settings,
    contact_to_world,
    mesh_pose,
    step_tolerance,
    to_local,
    to_world,
)
from .friction import captures, contact_tangential, held_by_any, keep_ahead, posed_at
from .narrow_phase import capsule_contact, convex_face_contact, mesh_contact

#: Sequential resolution rounds over all colliders per vertex and step (concave corners and several
#: colliders need more than one); a vertex still being moved after the last round is pinched.
MAX_ROUNDS = wp.constant(8)
#: Averaged-projection iterations that place a pinched vertex between the colliders that squeeze it.
SOFT_ITERATIONS = wp.constant(8)

FLAG_PASS1 = wp.constant(1)
FLAG_PASS2 = wp.constant(2)
FLAG_PINCHED = wp.constant(4)

#: Indices into the integer report filled by ``summarize``.
REPORT_PASS1 = wp.constant(0)
REPORT_PASS2 = wp.constant(1)
REPORT_PINCHED = wp.constant(2)
REPORT_QUERIES = wp.constant(3)


# ------------------------------------------------------------------------------------------------
# Broad phase and dispatch: one vertex step against every collider in range
# ------------------------------------------------------------------------------------------------


@wp.func
def boxes_overlap(lo_a: wp.vec3, hi_a: wp.vec3, lo_b: wp.vec3, hi_b: wp.vec3):
    return (
        lo_a[0] <= hi_b[0]
        and lo_b[0] <= hi_a[0]
        and lo_a[1] <= hi_b[1]
        and lo_b[1] <= hi_a[1]
        and lo_a[2] <= hi_b[2]
        and lo_b[2] <= hi_a[2]
    )


@wp.func
def collider_in_range(meshes: MeshColliders, capsules: CapsuleColliders, c: int, lo: wp.vec3, hi: wp.vec3, swept: int):
    """Broad phase of collider c (meshes first, then capsules) against the box lo..hi."""
    if c < meshes.count:
        if swept != 0:
            return boxes_overlap(lo, hi, meshes.swept_lower[c], meshes.swept_upper[c])
        return boxes_overlap(lo, hi, meshes.lower[c], meshes.upper[c])
    k = c - meshes.count
    if swept != 0:
        return boxes_overlap(lo, hi, capsules.swept_lower[k], capsules.swept_upper[k])
    return boxes_overlap(lo, hi, capsules.lower[k], capsules.upper[k])


@wp.func
def mesh_convex(meshes: MeshColliders, c: int, slot: int):
    """1 if mesh collider c is convex (up to 1e-4 of its thickness) at the pose s = slot / slots."""
    return int(meshes.concavity[c * (meshes.slots + 1) + slot] <= 1.0e-4 * meshes.thickness[c])


@wp.func
def colliders_in_range(meshes: MeshColliders, capsules: CapsuleColliders, x: wp.vec3, p: wp.vec3, swept: int):
    """(how many colliders the box of x and p overlaps, the last of them)."""
    lo = wp.min(x, p)
    hi = wp.max(x, p)
    in_range = int(0)
    last = int(-1)
    for c in range(meshes.count + capsules.count):
        if collider_in_range(meshes, capsules, c, lo, hi, swept):
            in_range += 1
            last = c
    return in_range, last


@wp.func
def collider_contact(
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    transforms: ColliderTransforms,
    c: int,
    x: wp.vec3,
    p: wp.vec3,
    s: float,
    displacement_scale: float,
    deep: int,
    want_face: int,
    history: History,
):
    """Contact (world space) of the step x -> p with collider c, which ends the step at frame
    parameter s and starts it at s - displacement_scale.  x is taken into the collider's local space at
    the start's pose and p at the end's, so the narrow phase sees the relative motion only."""
    start_s = s - displacement_scale
    if c < meshes.count:
        pose_start = mesh_pose(transforms, c, start_s)
        pose_end = mesh_pose(transforms, c, s)
        inv_scale = 1.0 / pose_end.scale
        deep_reach = float(0.0)
        if deep != 0:
            deep_reach = meshes.depth_reach[c] * inv_scale
        face_reach = float(0.0)
        if want_face != 0:
            face_reach = meshes.depth_reach[c] * inv_scale
        shift = meshes.translation[c] * displacement_scale
        shift[3] = meshes.translation[c][3]
        local = mesh_contact(
            meshes.ids[c], meshes.prev_ids[c], meshes.swept_ids[c], meshes.closed[c], meshes.thickness[c] * inv_scale,
            meshes.motion[c] * displacement_scale, deep_reach, face_reach,
            to_local(pose_start, x), to_local(pose_end, p), history, shift,
        )
        return contact_to_world(local, pose_end)
    k = c - meshes.count
    pose_start = capsule_pose(transforms, k, start_s)
    pose_end = capsule_pose(transforms, k, s)
    half, r = capsule_shape_at(transforms, k, s)
    local = capsule_contact(half, r, capsules.thickness[k], to_local(pose_start, x), to_local(pose_end, p), history)
    return contact_to_world(local, pose_end)


@wp.func
def resolve_step(
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    transforms: ColliderTransforms,
    records: CollisionRecords,
    i: int,
    x: wp.vec3,
    p: wp.vec3,
    s: float,
    displacement_scale: float,
    deep: int,
    friction: int,
    swept: int,
    slot: int,
    target: wp.vec3,
    capture_s: float,
):
    """Resolve the step x -> p of skin vertex i against every collider in range; the colliders end
    the step at the pose s = slot / slots.  Reads the vertex's contact cache from ``records``; its
    ``history`` rows are read by the narrow phase and updated with what it finds, its ``captured``
    and ``capture_direction`` rows decided toward ``target`` (whose surface normal is
    ``records.input_normal[i]``) at the pose ``capture_s`` when that is >= 0 (see
    ``contact_tangential``).

    Sequential rounds project onto one collider after the other until none moves the point by more
    than its tolerance.  A point still moved after MAX_ROUNDS is pinched: averaged projections then
    put it where the colliders' pushes balance.  When the only collider in range is a convex mesh,
    the vertex's cached face usually decides the step without any BVH query, and one projection
    needs no confirming round.  Returns (point, resolved, pinched, remaining penetration past the
    thickness, BVH queries, cached collider, cached face)."""
    count = meshes.count + capsules.count
    record_row = i * count
    cached_collider = records.cache_collider[i]
    cached_face = records.cache_face[i]
    in_range, only = colliders_in_range(meshes, capsules, x, p, swept)
    queries = int(0)
    target_normal = records.input_normal[i]
    # Captured vertices first: one held by a collider on an earlier frame is decided again at its
    # first step of a frame in range of it even when it does not touch it (the solve may have
    # lifted it off), and the step's end is kept ahead of the horizon of each collider holding it,
    # in range or not.
    for c in range(count):
        row = record_row + c
        held = records.captured[row]
        if (capture_s >= 0.0 and held < 0 and wp.length_sq(records.capture_direction[row]) > 0.0
                and posed_at(meshes, transforms, c, s, capture_s) != 0
                and collider_in_range(meshes, capsules, c, wp.min(x, p), wp.max(x, p), swept)):
            held, direction = captures(meshes, capsules, transforms, c, x, target, target_normal, s, capture_s,
                                       records.capture_direction[row])
            records.captured[row] = held
            records.capture_direction[row] = direction
            if c < meshes.count:
                queries += 2
        if held > 0:
            p = keep_ahead(meshes, capsules, transforms, c, x, p, s, records.capture_direction[row])
    convex = int(0)
    if in_range == 1 and only < meshes.count:
        convex = mesh_convex(meshes, only, slot)
    face_collider = cached_collider
    face = cached_face

    motion = float(0.0)
    convex_start = convex
    if convex != 0:
        motion = meshes.motion[only] * displacement_scale
        if motion > 0.0 and meshes.translation[only][3] <= 0.0:
            # One face's plane at both ends of a step proves nothing about a collider that moves
            # by its points during it: the continuous test decides.  (A translating one is still
            # relative to a start carried with it.)
            convex_start = 0
    if convex_start != 0 and cached_collider == only and cached_face >= 0:
        pose_start = mesh_pose(transforms, only, s - displacement_scale)
        pose_end = mesh_pose(transforms, only, s)
        carried = wp.vec3(0.0)
        if motion > 0.0:
            translation = meshes.translation[only]
            carried = wp.vec3(translation[0], translation[1], translation[2]) * displacement_scale
        local_x = to_local(pose_start, x) + carried
        local_p = to_local(pose_end, p)
        local_thickness = meshes.thickness[only] / pose_end.scale
        decided, q, n, anchor, hit = convex_face_contact(meshes.ids[only], cached_face, local_thickness, local_x, local_p)
        # Any face's plane proves as much as the cached one's: where the step left the cached face,
        # the faces across its edges, where a vertex sliding over the collider goes next, are tried
        # before the BVH (and the one that decides is cached).
        if decided == 0:
            neighbors = meshes.face_neighbors[meshes.face_first[only] + cached_face]
            for k in range(3):
                if decided == 0 and neighbors[k] >= 0:
                    decided, q, n, anchor, hit = convex_face_contact(meshes.ids[only], neighbors[k],
                                                                     local_thickness, local_x, local_p)
                    if decided != 0:
                        face = neighbors[k]
        if decided != 0:
            if hit == 0:
                return p, 0, 0, float(0.0), queries, face_collider, face
            q = to_world(pose_end, q)
            n = wp.quat_rotate(pose_end.rotation, n)
            anchor = to_world(pose_end, anchor)
            q, held_queries = contact_tangential(meshes, capsules, transforms, only, q, p, anchor, n, s, friction,
                                                 target, target_normal, capture_s, records, record_row + only)
            queries += held_queries
            # (unless the push brings another collider into range: then the rounds below)
            still, last = colliders_in_range(meshes, capsules, x, q, swept)
            if still == 1:
                known = records.history[record_row + only]
                known.side = 1
                known.face = face
                records.history[record_row + only] = known
                correction = wp.length(q - p)
                if correction > step_tolerance(meshes.thickness[only], q):
                    return q, 1, 0, float(0.0), queries, face_collider, face
                return q, 0, 0, correction, queries, face_collider, face

    resolved = int(0)
    moved = int(0)
    last_hits = int(0)
    remaining = float(0.0)
    for r in range(MAX_ROUNDS):
        moved = int(0)
        last_hits = int(0)
        remaining = float(0.0)
        confirmed = int(0)
        for c in range(count):
            if collider_in_range(meshes, capsules, c, wp.min(x, p), wp.max(x, p), swept):
                known = records.history[record_row + c]
                ct = collider_contact(meshes, capsules, transforms, c, x, p, s, displacement_scale, deep, convex, known)
                queries += ct.queries
                if ct.record != 0:
                    known.side = ct.side
                    known.normal = ct.history_normal
                    if ct.face >= 0:
                        known.face = ct.face
                    records.history[record_row + c] = known
                if convex != 0 and ct.face >= 0:
                    face_collider = c
                    face = ct.face
                if ct.hit != 0:
                    settings = collider_settings(meshes, capsules, c)
                    thickness = settings[0]
                    q = ct.point
                    # A convex collider lies behind the contact plane (through q - thickness n):
                    # from a start in front of it, the projected point (friction keeps it on the
                    # offset plane) is clear of the collider, so it needs no confirming round.
                    if convex != 0 and r == 0 and wp.dot(ct.anchor - q, ct.normal) + thickness >= -step_tolerance(thickness, q):
                        confirmed = int(1)
                    if r == 0:
                        q, held_queries = contact_tangential(meshes, capsules, transforms, c, q, p, ct.anchor,
                                                             ct.normal, s, friction, target, target_normal, capture_s,
                                                             records, record_row + c)
                        queries += held_queries
                    correction = wp.length(q - p)
                    last_hits += 1
                    remaining = wp.max(remaining, correction)
                    if correction > step_tolerance(thickness, q):
                        moved = int(1)
                    p = q
        if moved == 0:
            break
        resolved = int(1)
        if confirmed != 0:
            still, last = colliders_in_range(meshes, capsules, x, p, swept)
            if still == 1:
                moved = int(0)
                remaining = float(0.0)
                break

    pinched = moved
    if pinched != 0:
        # Jacobi averaging with a fixed divisor (the colliders met in the last round): pushes of
        # equal size and opposite direction cancel instead of alternating.
        share = 1.0 / float(wp.max(last_hits, 1))
        for k in range(SOFT_ITERATIONS + 1):
            total = wp.vec3(0.0)
            largest = float(0.0)
            for c in range(count):
                if collider_in_range(meshes, capsules, c, wp.min(x, p), wp.max(x, p), swept):
                    known = records.history[record_row + c]
                    ct = collider_contact(meshes, capsules, transforms, c, x, p, s, displacement_scale, deep, 0, known)
                    queries += ct.queries
                    if ct.hit != 0:
                        total += ct.point - p
                        largest = wp.max(largest, wp.length(ct.point - p))
            remaining = largest
            if k < SOFT_ITERATIONS:
                p = p + total * share
    return p, resolved, pinched, remaining, queries, face_collider, face


# ------------------------------------------------------------------------------------------------
# Kernels of the passes
# ------------------------------------------------------------------------------------------------


@wp.kernel
def set_pass2_pose(s: float, slot: int, pose: wp.array(dtype=float)):
    """Pass 2's collider pose: frame parameter s and its pose slot (read by ``pass2_resolve``)."""
    pose[0] = s
    pose[1] = float(slot)


@wp.kernel
def to_vec3f(src: wp.array(dtype=Any), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    v = src[i]
    dst[i] = wp.vec3(float(v[0]), float(v[1]), float(v[2]))


@wp.kernel
def accumulate_normals(points: wp.array(dtype=wp.vec3), triangles: wp.array(dtype=wp.int32),
                       normals: wp.array(dtype=wp.vec3)):
    """Add each triangle's area-weighted normal to its corners' (``normals`` zeroed before): the
    input's surface normals (``CollisionRecords.input_normal``), which only pass 1's capture reads
    (up to length and sign)."""
    t = wp.tid()
    i = triangles[3 * t]
    j = triangles[3 * t + 1]
    k = triangles[3 * t + 2]
    n = wp.cross(points[j] - points[i], points[k] - points[i])
    wp.atomic_add(normals, i, n)
    wp.atomic_add(normals, j, n)
    wp.atomic_add(normals, k, n)


@wp.kernel
def broad_phase(
    previous: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    has_previous: int,
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    positions: wp.array(dtype=wp.vec3),
    candidates: wp.array(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32),
):
    """Pass-1 broad phase: a vertex whose path over the frame (previous -> target box) overlaps no
    collider's swept bounds goes straight to its target; the others are listed for the substeps."""
    i = wp.tid()
    t = target[i]
    x = t
    if has_previous != 0:
        x = previous[i]
    lo = wp.min(x, t)
    hi = wp.max(x, t)
    touch = int(0)
    for c in range(meshes.count + capsules.count):
        if collider_in_range(meshes, capsules, c, lo, hi, 1):
            touch = int(1)
    if touch != 0:
        positions[i] = x
        candidates[wp.atomic_add(candidate_count, 0, 1)] = i
    else:
        positions[i] = t


@wp.kernel
def pass1_substep(
    candidates: wp.array(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32),
    target: wp.array(dtype=wp.vec3),
    weight: wp.array(dtype=float),
    step_fraction: float,
    s: float,
    slot: int,
    displacement_scale: float,
    deep: int,
    s_end: float,
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    transforms: ColliderTransforms,
    positions: wp.array(dtype=wp.vec3),
    records: CollisionRecords,
):
    """One pass-1 substep for a listed vertex: step ``step_fraction`` of the way from its current
    position to its target, against the colliders at frame parameter s = slot / slots, with friction;
    each contact decides whether the collider captures the vertex (``contact_tangential``), at the
    pose s_end where ``target`` is reached (``records.input_normal``: the input's surface normals)."""
    tid = wp.tid()
    if tid >= candidate_count[0]:
        return
    i = candidates[tid]
    x = positions[i]
    y = x + (target[i] - x) * step_fraction
    w = weight[i]
    count = meshes.count + capsules.count
    in_range, only = colliders_in_range(meshes, capsules, x, y, 1)
    if w <= 0.0 or (in_range == 0 and held_by_any(records, i * count, count) == 0):
        positions[i] = y
        records.penetration[i] = 0.0
        return
    p, resolved, pinched, remaining, nq, collider, face = resolve_step(
        meshes, capsules, transforms, records, i, x, y, s, displacement_scale, deep, 1, 1, slot, target[i], s_end,
    )
    positions[i] = y + w * (p - y)
    records.penetration[i] = w * remaining
    records.cache_collider[i] = collider
    records.cache_face[i] = face
    records.queries[i] = records.queries[i] + nq
    if resolved != 0:
        records.flags[i] = records.flags[i] | FLAG_PASS1
    if pinched != 0:
        records.flags[i] = records.flags[i] | FLAG_PINCHED


@wp.kernel
def pass2_resolve(
    x_prev: wp.array(dtype=Any),
    x_next: wp.array(dtype=Any),
    weight: wp.array(dtype=float),
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    transforms: ColliderTransforms,
    pose: wp.array(dtype=float),
    records: CollisionRecords,
):
    """Pass 2: the move of one solver iteration, x_prev -> x_next, against the colliders at frame
    parameter s = pose[0], pose slot pose[1] (the current frame, s = 1, but for a dynamics
    substep); x_next is resolved hard, in place, frictionless except for the vertices pass 1 found
    captured, which stay where they touch their collider and ahead of its horizon.  Vertices that
    touch nothing are not written.  The pose is read from the device so that a captured loop serves
    every substep; inside the frame the colliders are found through their bounds over the whole
    frame."""
    i = wp.tid()
    w = weight[i]
    if w <= 0.0:
        records.penetration[i] = 0.0
        return
    v = x_next[i]
    u = x_prev[i]
    p0 = wp.vec3(float(v[0]), float(v[1]), float(v[2]))
    x = wp.vec3(float(u[0]), float(u[1]), float(u[2]))
    s = pose[0]
    swept = int(0)
    if s < 1.0:
        swept = 1
    count = meshes.count + capsules.count
    in_range, only = colliders_in_range(meshes, capsules, x, p0, swept)
    if in_range == 0 and held_by_any(records, i * count, count) == 0:
        # (decided here: resolve_step's set-up costs a thread more than this test)
        records.penetration[i] = 0.0
        return
    p, resolved, pinched, remaining, nq, collider, face = resolve_step(
        meshes, capsules, transforms, records, i, x, p0, s, 0.0, 0, 0, swept, int(pose[1]), p0, -1.0,
    )
    records.penetration[i] = w * remaining
    # (written only when it changed: by a query, or by a face next to the cached one deciding)
    if nq > 0 or face != records.cache_face[i]:
        records.cache_collider[i] = collider
        records.cache_face[i] = face
    if nq > 0:
        records.queries[i] = records.queries[i] + nq
    if wp.length_sq(p - p0) > 0.0:
        x_next[i] = type(v)(p0 + w * (p - p0))
    if resolved != 0:
        records.flags[i] = records.flags[i] | FLAG_PASS2
    if pinched != 0:
        records.flags[i] = records.flags[i] | FLAG_PINCHED


@wp.kernel
def summarize(records: CollisionRecords, counts: wp.array(dtype=wp.int32), deepest: wp.array(dtype=float)):
    """Frame report: counts of flagged vertices, BVH queries and the deepest remaining penetration."""
    i = wp.tid()
    f = records.flags[i]
    if (f & FLAG_PASS1) != 0:
        wp.atomic_add(counts, REPORT_PASS1, 1)
    if (f & FLAG_PASS2) != 0:
        wp.atomic_add(counts, REPORT_PASS2, 1)
    if (f & FLAG_PINCHED) != 0:
        wp.atomic_add(counts, REPORT_PINCHED, 1)
    if records.queries[i] > 0:
        wp.atomic_add(counts, REPORT_QUERIES, records.queries[i])
    if records.penetration[i] > 0.0:
        wp.atomic_max(deepest, 0, records.penetration[i])


for _vec in (wp.vec3f, wp.vec3d):
    wp.overload(to_vec3f, {"src": wp.array(dtype=_vec), "dst": wp.array(dtype=wp.vec3)})
    wp.overload(pass2_resolve, {"x_prev": wp.array(dtype=_vec), "x_next": wp.array(dtype=_vec)})
del _vec
