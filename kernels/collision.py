"""Collision kernels: a skin vertex against kinematic mesh, sphere and capsule colliders.

One thread per skin vertex; every kernel writes only its own vertex (the broad phase also appends
to a candidate list through one atomic counter), so the per-vertex results do not depend on the
order in which threads run.

The narrow phase works on one *step* of a vertex: it starts at ``x`` (against the collider's pose
at the start of the step) and wants to end at ``p`` (against the pose at its end).  Carrying x with
the displacement of the surface point nearest to it turns the collider's motion into relative
motion, so one segment test against the end pose catches a collider that sweeps over a still vertex
as well as a vertex that moves through a still collider.  Pass 2 is the same code with a still
collider.

A collider's *thickness* is the contact offset: a resolved vertex ends at least that far outside a
closed collider, or on the side it came from of an open one.
"""

from typing import Any

import warp as wp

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


@wp.struct
class MeshColliders:
    """Triangle-mesh colliders, one entry per collider (device arrays, updated in place per frame).

    ``ids`` are the meshes at the end of the current step; ``prev_ids`` the meshes at its start
    (a second BVH for colliders that move this frame, the same one for the others).  Both carry the
    points' displacement over the frame as their velocities."""

    count: int
    ids: wp.array(dtype=wp.uint64)
    prev_ids: wp.array(dtype=wp.uint64)
    closed: wp.array(dtype=wp.int32)  # 1: watertight, outward-oriented, so "inside" is defined
    thickness: wp.array(dtype=float)
    friction_static: wp.array(dtype=float)
    friction_kinetic: wp.array(dtype=float)
    motion: wp.array(dtype=float)  # largest point displacement over the frame
    depth_reach: wp.array(dtype=float)  # bounding-box diagonal at the current pose (deep inside test)
    swept_lower: wp.array(dtype=wp.vec3)  # bounds over the whole frame, inflated by the thickness
    swept_upper: wp.array(dtype=wp.vec3)
    lower: wp.array(dtype=wp.vec3)  # bounds at the current pose, inflated by the thickness
    upper: wp.array(dtype=wp.vec3)
    # Largest concavity (how far a face's neighbour rises above its plane) at each pose s = j / slots,
    # j = 0..slots, row per collider; +inf for meshes that are not one closed component.
    concavity: wp.array(dtype=float)
    slots: int


@wp.struct
class CapsuleColliders:
    """Analytic capsules (a sphere is a capsule with a == b) at the previous (0) and current (1) pose."""

    count: int
    a0: wp.array(dtype=wp.vec3)
    b0: wp.array(dtype=wp.vec3)
    r0: wp.array(dtype=float)
    a1: wp.array(dtype=wp.vec3)
    b1: wp.array(dtype=wp.vec3)
    r1: wp.array(dtype=float)
    thickness: wp.array(dtype=float)
    friction_static: wp.array(dtype=float)
    friction_kinetic: wp.array(dtype=float)
    swept_lower: wp.array(dtype=wp.vec3)
    swept_upper: wp.array(dtype=wp.vec3)
    lower: wp.array(dtype=wp.vec3)
    upper: wp.array(dtype=wp.vec3)


# ------------------------------------------------------------------------------------------------
# Geometry helpers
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
def step_tolerance(thickness: float, p: wp.vec3):
    """Corrections below this count as converged: a small fraction of the thickness, but never below
    the float32 resolution of the coordinates."""
    scale = wp.max(wp.max(wp.abs(p[0]), wp.abs(p[1])), wp.max(wp.abs(p[2]), 1.0))
    return 1.0e-4 * thickness + 2.0e-6 * scale


@wp.func
def any_perpendicular(v: wp.vec3):
    """A unit vector perpendicular to v (v may be zero)."""
    if wp.abs(v[0]) < 0.9:
        w = wp.cross(v, wp.vec3(1.0, 0.0, 0.0))
    else:
        w = wp.cross(v, wp.vec3(0.0, 1.0, 0.0))
    length = wp.length(w)
    if length > 0.0:
        return w / length
    return wp.vec3(0.0, 0.0, 1.0)


@wp.func
def sphere_entry(o: wp.vec3, d: wp.vec3, max_t: float, c: wp.vec3, radius: float):
    """Distance along the unit direction d at which the ray from o (outside) enters the sphere, or -1."""
    oc = o - c
    b = wp.dot(d, oc)
    h = b * b - (wp.dot(oc, oc) - radius * radius)
    if h < 0.0:
        return -1.0
    t = -b - wp.sqrt(h)
    if t < 0.0 or t > max_t:
        return -1.0
    return t


@wp.func
def capsule_entry(o: wp.vec3, seg: wp.vec3, a: wp.vec3, b: wp.vec3, radius: float):
    """Segment parameter in [0, 1] where o + t seg enters the capsule (a, b, radius), or -1.
    o must lie outside the capsule.  The first entry into the union of the cylinder body and the
    two end spheres is the first entry into the capsule."""
    length = wp.length(seg)
    if length <= 0.0:
        return -1.0
    d = seg / length
    best = float(-1.0)
    ba = b - a
    baba = wp.dot(ba, ba)
    if baba > 0.0:
        oa = o - a
        bard = wp.dot(ba, d)
        baoa = wp.dot(ba, oa)
        qa = baba - bard * bard
        qb = baba * wp.dot(d, oa) - baoa * bard
        qc = baba * wp.dot(oa, oa) - baoa * baoa - radius * radius * baba
        h = qb * qb - qa * qc
        if qa > 1.0e-6 * baba and h >= 0.0:
            t = (-qb - wp.sqrt(h)) / qa
            y = baoa + t * bard
            if t >= 0.0 and t <= length and y >= 0.0 and y <= baba:
                best = t
    ta = sphere_entry(o, d, length, a, radius)
    if ta >= 0.0 and (best < 0.0 or ta < best):
        best = ta
    tb = sphere_entry(o, d, length, b, radius)
    if tb >= 0.0 and (best < 0.0 or tb < best):
        best = tb
    if best < 0.0:
        return -1.0
    return best / length


@wp.func
def entry_point(start: wp.vec3, seg: wp.vec3, t_hit: float, n: wp.vec3, thickness: float):
    """Where the segment start + t seg, hitting a surface with normal n at t_hit, entered the
    thickness layer in front of it (start itself when it began inside the layer)."""
    approach = -wp.dot(seg, n)
    t = t_hit
    if approach > 0.0:
        t = wp.max(t_hit - thickness / approach, 0.0)
    return start + t * seg


@wp.func
def closest_on_segment(a: wp.vec3, b: wp.vec3, p: wp.vec3):
    """Parameter in [0, 1] of the point of segment a-b closest to p."""
    ab = b - a
    ab2 = wp.dot(ab, ab)
    if ab2 <= 0.0:
        return 0.0
    return wp.clamp(wp.dot(p - a, ab) / ab2, 0.0, 1.0)


# ------------------------------------------------------------------------------------------------
# Narrow phase: one vertex step against one collider
# ------------------------------------------------------------------------------------------------


@wp.func
def mesh_contact(
    mesh: wp.uint64,
    mesh_prev: wp.uint64,
    closed: int,
    thickness: float,
    motion: float,
    deep_reach: float,
    face_reach: float,
    displacement_scale: float,
    x: wp.vec3,
    p: wp.vec3,
):
    """Resolve the step x -> p against a mesh collider that moves by at most ``motion`` over the step.

    Returns (resolved end, unit contact normal on the vertex's side, friction anchor, 1 if in
    contact else 0, BVH queries made, face).  The anchor is where the contact began, carried with
    the surface: the start of a step that ends inside the thickness layer, or where a crossing step
    entered the layer.  ``face`` is the contact face, else the face nearest to p within
    ``face_reach`` (-1 if none): a cache for ``convex_face_contact``."""
    zero = wp.vec3(0.0)
    queries = int(0)
    # Nothing farther than this from x can be reached during the step.
    reach = wp.length(p - x) + motion + thickness * 1.001
    start = x
    if motion > 0.0:
        # Carry x with the surface point nearest to it at the start of the step (the previous BVH).
        near = wp.mesh_query_point_no_sign(mesh_prev, x, reach)
        queries += 1
        if not near.result:
            return p, zero, x, 0, queries, -1
        start = x + wp.mesh_eval_velocity(mesh_prev, near.face, near.u, near.v) * displacement_scale

    # Crossing test in the collider's frame, first: a crossing needs no closest point.  A segment
    # ending exactly on a face is not reported at t = 1, hence the slack of half a thickness past
    # the end.  The end goes onto the hit face's plane (its contact point is the foot of p there)
    # plus the thickness: frictionless, the move keeps its tangential part; friction is applied on
    # top.  Every point of the slackened segment lies within ``reach`` of p, so a crossing is found
    # exactly when the closest-point query below would find a face.
    seg = p - start
    seg_length = wp.length(seg)
    if seg_length > 0.0:
        ray = wp.mesh_query_ray(mesh, start, seg, 1.0 + 0.5 * thickness / seg_length)
        queries += 1
        if ray.result:
            front = wp.dot(seg, ray.normal) < 0.0
            # A closed collider is left through a back face: that step needs no crossing fix.
            if front or closed == 0:
                n = ray.normal
                if not front:
                    n = -n
                hit = start + ray.t * seg
                q = p + (thickness - wp.dot(p - hit, n)) * n
                return q, n, entry_point(start, seg, ray.t, n, thickness), 1, queries, ray.face

    if closed != 0:
        reach = wp.max(reach, deep_reach)
    # A wider query costs about the same and finds a face to cache; contacts still need ``reach``.
    query = wp.mesh_query_point_sign_normal(mesh, p, wp.max(reach, face_reach))
    queries += 1
    if not query.result:
        return p, zero, start, 0, queries, -1
    closest = wp.mesh_eval_position(mesh, query.face, query.u, query.v)
    offset = p - closest
    dist = wp.length(offset)
    if dist >= reach:
        return p, zero, start, 0, queries, query.face
    inside = closed != 0 and query.sign < 0.0
    if not inside and dist >= thickness:
        return p, zero, start, 0, queries, query.face
    if dist > 1.0e-6 * thickness:
        n = offset / dist
        if inside:
            n = -n
    else:
        # On the surface: the face normal, to the pseudo-normal side (always outward when closed).
        n = wp.mesh_eval_face_normal(mesh, query.face)
        if closed == 0 and query.sign < 0.0:
            n = -n
    return closest + thickness * n, n, start, 1, queries, query.face


@wp.func
def face_plane(mesh: wp.uint64, face: int):
    """(first corner, unit normal, corners b and c, 1 if the face is not degenerate) of a mesh face
    at the mesh's current points."""
    m = wp.mesh_get(mesh)
    a = m.points[m.indices[3 * face]]
    b = m.points[m.indices[3 * face + 1]]
    c = m.points[m.indices[3 * face + 2]]
    normal = wp.cross(b - a, c - a)
    length = wp.length(normal)
    scale = wp.length_sq(b - a) + wp.length_sq(c - a) + wp.length_sq(c - b)
    if length <= 1.0e-6 * scale:
        return a, wp.vec3(0.0), b, c, 0
    return a, normal / length, b, c, 1


@wp.func
def barycentric_inside(a: wp.vec3, b: wp.vec3, c: wp.vec3, z: wp.vec3):
    """(u, v, 1 if z, a point of the plane of a, b, c, lies in the triangle): z = u a + v b + (1-u-v) c."""
    v0 = b - a
    v1 = c - a
    v2 = z - a
    d00 = wp.dot(v0, v0)
    d01 = wp.dot(v0, v1)
    d11 = wp.dot(v1, v1)
    d20 = wp.dot(v2, v0)
    d21 = wp.dot(v2, v1)
    denom = d00 * d11 - d01 * d01
    wb = (d11 * d20 - d01 * d21) / denom
    wc = (d00 * d21 - d01 * d20) / denom
    wa = 1.0 - wb - wc
    return wa, wb, int(wa >= 0.0 and wb >= 0.0 and wc >= 0.0)


@wp.func
def convex_face_contact(
    mesh: wp.uint64,
    mesh_prev: wp.uint64,
    face: int,
    thickness: float,
    motion: float,
    displacement_scale: float,
    x: wp.vec3,
    p: wp.vec3,
):
    """``mesh_contact`` for a convex collider from one cached face, without BVH queries.

    A convex collider lies behind the plane of each of its faces.  So a step that stays in front of
    the face's plane by the thickness touches nothing, and a step whose foot (proximity) or plane
    crossing (crossing) lies on the face has that face as its contact: the result is the one the
    queries would give.  Returns (decided, resolved end, normal, anchor, hit); decided = 0 when the
    face proves nothing (the caller then queries the BVH)."""
    zero = wp.vec3(0.0)
    start = x
    if motion > 0.0:
        reach = wp.length(p - x) + motion + thickness * 1.001
        a0, n0, b0, c0, ok0 = face_plane(mesh_prev, face)
        h0 = wp.dot(x - a0, n0)
        if ok0 == 0 or h0 < 0.0:
            return 0, p, zero, x, 0
        if h0 >= reach:
            return 1, p, zero, x, 0  # the collider is out of reach at the step's start
        u0, v0, in0 = barycentric_inside(a0, b0, c0, x - h0 * n0)
        if in0 == 0:
            return 0, p, zero, x, 0
        start = x + wp.mesh_eval_velocity(mesh_prev, face, u0, v0) * displacement_scale
    a, n, b, c, ok = face_plane(mesh, face)
    hs = wp.dot(start - a, n)
    if ok == 0 or hs < 0.0:
        return 0, p, zero, start, 0
    hp = wp.dot(p - a, n)
    if hp >= thickness:
        return 1, p, zero, start, 0
    seg = p - start
    seg_length = wp.length(seg)
    approach = -wp.dot(seg, n)
    if seg_length > 0.0 and approach > 0.0:
        t_hit = hs / approach
        if t_hit <= 1.0 + 0.5 * thickness / seg_length:
            # The slackened segment reaches the plane: a crossing, onto the face's plane.
            u, v, inside = barycentric_inside(a, b, c, start + t_hit * seg)
            if inside == 0:
                return 0, p, zero, start, 0
            return 1, p + (thickness - hp) * n, n, entry_point(start, seg, t_hit, n, thickness), 1
    u, v, inside = barycentric_inside(a, b, c, p - hp * n)
    if inside == 0:
        return 0, p, zero, start, 0
    return 1, p + (thickness - hp) * n, n, start, 1


@wp.func
def capsule_contact(
    a: wp.vec3, b: wp.vec3, radius: float, da: wp.vec3, db: wp.vec3, thickness: float, x: wp.vec3, p: wp.vec3
):
    """Resolve the step x -> p against a capsule whose end points moved by da, db over the step
    (to a, b).  Same returns and rules as ``mesh_contact``: the crossing test is against the capsule
    itself, the proximity test against its offset surface (radius + thickness)."""
    zero = wp.vec3(0.0)
    offset_radius = radius + thickness
    t0 = closest_on_segment(a - da, b - db, x)
    start = x + da * (1.0 - t0) + db * t0

    if wp.length(start - (a + closest_on_segment(a, b, start) * (b - a))) > radius:
        hit_t = capsule_entry(start, p - start, a, b, radius)
        if hit_t >= 0.0:
            hit = start + hit_t * (p - start)
            n = hit - (a + closest_on_segment(a, b, hit) * (b - a))
            n_length = wp.length(n)
            if n_length > 0.0:
                n = n / n_length
            else:
                n = any_perpendicular(b - a)
            # As for meshes: onto the hit's tangent plane, offset by the thickness.
            return p + (thickness - wp.dot(p - hit, n)) * n, n, entry_point(start, p - start, hit_t, n, thickness), 1

    axis_point = a + closest_on_segment(a, b, p) * (b - a)
    offset = p - axis_point
    dist = wp.length(offset)
    if dist >= offset_radius:
        return p, zero, start, 0
    if dist > 1.0e-6 * offset_radius:
        n = offset / dist
    else:
        # On the axis: leave toward where the vertex came from, else any side.
        back = start - axis_point
        back = back - wp.dot(back, b - a) / wp.max(wp.dot(b - a, b - a), 1.0e-30) * (b - a)
        if wp.length(back) > 0.0:
            n = wp.normalize(back)
        else:
            n = any_perpendicular(b - a)
    return axis_point + offset_radius * n, n, start, 1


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
    c: int,
    x: wp.vec3,
    p: wp.vec3,
    s: float,
    displacement_scale: float,
    deep: int,
    want_face: int,
):
    """Contact of the step x -> p with collider c at frame parameter s: (resolved end, normal,
    friction anchor, hit, thickness, mu_static, mu_kinetic, BVH queries, mesh face or -1)."""
    if c < meshes.count:
        deep_reach = float(0.0)
        if deep != 0:
            deep_reach = meshes.depth_reach[c]
        face_reach = float(0.0)
        if want_face != 0:
            face_reach = meshes.depth_reach[c]
        q, n, anchor, hit, queries, face = mesh_contact(
            meshes.ids[c], meshes.prev_ids[c], meshes.closed[c], meshes.thickness[c],
            meshes.motion[c] * displacement_scale, deep_reach, face_reach, displacement_scale, x, p,
        )
        return q, n, anchor, hit, meshes.thickness[c], meshes.friction_static[c], meshes.friction_kinetic[c], queries, face
    k = c - meshes.count
    a = capsules.a0[k] * (1.0 - s) + capsules.a1[k] * s
    b = capsules.b0[k] * (1.0 - s) + capsules.b1[k] * s
    r = capsules.r0[k] * (1.0 - s) + capsules.r1[k] * s
    da = (capsules.a1[k] - capsules.a0[k]) * displacement_scale
    db = (capsules.b1[k] - capsules.b0[k]) * displacement_scale
    q, n, anchor, hit = capsule_contact(a, b, r, da, db, capsules.thickness[k], x, p)
    return q, n, anchor, hit, capsules.thickness[k], capsules.friction_static[k], capsules.friction_kinetic[k], 0, -1


@wp.func
def resolve_step(
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    x: wp.vec3,
    p: wp.vec3,
    s: float,
    displacement_scale: float,
    deep: int,
    friction: int,
    swept: int,
    slot: int,
    cached_collider: int,
    cached_face: int,
):
    """Resolve the step x -> p against every collider in range; the colliders end the step at the
    pose s = slot / slots.

    Sequential rounds project onto one collider after the other until none moves the point by more
    than its tolerance.  A point still moved after MAX_ROUNDS is pinched: averaged projections then
    put it where the colliders' pushes balance.  When the only collider in range is a convex mesh,
    the vertex's cached face usually decides the step without any BVH query, and one projection
    needs no confirming round.  Returns (point, resolved, pinched, remaining penetration past the
    thickness, BVH queries, cached collider, cached face)."""
    count = meshes.count + capsules.count
    in_range, only = colliders_in_range(meshes, capsules, x, p, swept)
    convex = int(0)
    if in_range == 1 and only < meshes.count:
        convex = mesh_convex(meshes, only, slot)
    queries = int(0)
    face_collider = cached_collider
    face = cached_face

    motion = float(0.0)
    convex_start = convex
    if convex != 0:
        motion = meshes.motion[only] * displacement_scale
        if motion > 0.0:
            convex_start = mesh_convex(meshes, only, slot - 1)
    if convex_start != 0 and cached_collider == only and cached_face >= 0:
        decided, q, n, anchor, hit = convex_face_contact(
            meshes.ids[only], meshes.prev_ids[only], cached_face, meshes.thickness[only], motion,
            displacement_scale, x, p,
        )
        if decided != 0:
            if hit == 0:
                return p, 0, 0, float(0.0), 0, face_collider, face
            if friction != 0:
                q = apply_friction(q, p, anchor, n, meshes.friction_static[only], meshes.friction_kinetic[only])
            # (unless the push brings another collider into range: then the rounds below)
            still, last = colliders_in_range(meshes, capsules, x, q, swept)
            if still == 1:
                correction = wp.length(q - p)
                if correction > step_tolerance(meshes.thickness[only], q):
                    return q, 1, 0, float(0.0), 0, face_collider, face
                return q, 0, 0, correction, 0, face_collider, face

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
                q, n, anchor, hit, thickness, mu_s, mu_k, nq, f = collider_contact(
                    meshes, capsules, c, x, p, s, displacement_scale, deep, convex
                )
                queries += nq
                if convex != 0 and f >= 0:
                    face_collider = c
                    face = f
                if hit != 0:
                    # A convex collider lies behind the contact plane (through q - thickness n):
                    # from a start in front of it, the projected point (friction keeps it on the
                    # offset plane) is clear of the collider, so it needs no confirming round.
                    if convex != 0 and r == 0 and wp.dot(anchor - q, n) + thickness >= -step_tolerance(thickness, q):
                        confirmed = int(1)
                    if friction != 0 and r == 0:
                        q = apply_friction(q, p, anchor, n, mu_s, mu_k)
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
                    q, n, anchor, hit, thickness, mu_s, mu_k, nq, f = collider_contact(
                        meshes, capsules, c, x, p, s, displacement_scale, deep, 0
                    )
                    queries += nq
                    if hit != 0:
                        total += q - p
                        largest = wp.max(largest, wp.length(q - p))
            remaining = largest
            if k < SOFT_ITERATIONS:
                p = p + total * share
    return p, resolved, pinched, remaining, queries, face_collider, face


# ------------------------------------------------------------------------------------------------
# Kernels
# ------------------------------------------------------------------------------------------------


@wp.kernel
def interpolate_points(
    points_prev: wp.array(dtype=wp.vec3), points_curr: wp.array(dtype=wp.vec3), s: float, out: wp.array(dtype=wp.vec3)
):
    """Collider points at frame parameter s (s = 1 gives points_curr exactly)."""
    i = wp.tid()
    out[i] = points_prev[i] * (1.0 - s) + points_curr[i] * s


@wp.kernel
def mesh_frame_reset(
    row: int,
    slots: int,
    concavity_init: float,
    motion: wp.array(dtype=float),
    swept_lower: wp.array(dtype=wp.vec3),
    swept_upper: wp.array(dtype=wp.vec3),
    lower: wp.array(dtype=wp.vec3),
    upper: wp.array(dtype=wp.vec3),
    concavity: wp.array(dtype=float),
):
    """Empty reductions of mesh collider ``row`` before ``mesh_frame_motion`` and ``mesh_concavity``."""
    big = 1.0e30
    motion[row] = 0.0
    swept_lower[row] = wp.vec3(big)
    swept_upper[row] = wp.vec3(-big)
    lower[row] = wp.vec3(big)
    upper[row] = wp.vec3(-big)
    for j in range(slots + 1):
        concavity[row * (slots + 1) + j] = concavity_init


@wp.kernel
def mesh_frame_motion(
    points_prev: wp.array(dtype=wp.vec3),
    points_curr: wp.array(dtype=wp.vec3),
    row: int,
    displacement: wp.array(dtype=wp.vec3),
    motion: wp.array(dtype=float),
    swept_lower: wp.array(dtype=wp.vec3),
    swept_upper: wp.array(dtype=wp.vec3),
    lower: wp.array(dtype=wp.vec3),
    upper: wp.array(dtype=wp.vec3),
):
    """Per collider point: its displacement over the frame, and the reductions of mesh collider ``row``
    (largest squared displacement, bounds over both poses and at the current pose; unpadded)."""
    i = wp.tid()
    p0 = points_prev[i]
    p1 = points_curr[i]
    step = p1 - p0
    displacement[i] = step
    wp.atomic_max(motion, row, wp.length_sq(step))
    wp.atomic_min(swept_lower, row, wp.min(p0, p1))
    wp.atomic_max(swept_upper, row, wp.max(p0, p1))
    wp.atomic_min(lower, row, p1)
    wp.atomic_max(upper, row, p1)


@wp.kernel
def mesh_frame_bounds(
    row: int,
    thickness: wp.array(dtype=float),
    motion: wp.array(dtype=float),
    depth_reach: wp.array(dtype=float),
    swept_lower: wp.array(dtype=wp.vec3),
    swept_upper: wp.array(dtype=wp.vec3),
    lower: wp.array(dtype=wp.vec3),
    upper: wp.array(dtype=wp.vec3),
):
    """Finish the reductions of ``mesh_frame_motion``: motion as a length, bounds padded by the
    thickness, and the deep-inside reach (current diagonal plus twice the thickness)."""
    pad = wp.vec3(thickness[row])
    motion[row] = wp.sqrt(motion[row])
    depth_reach[row] = wp.length(upper[row] - lower[row]) + 2.0 * thickness[row]
    swept_lower[row] = swept_lower[row] - pad
    swept_upper[row] = swept_upper[row] + pad
    lower[row] = lower[row] - pad
    upper[row] = upper[row] + pad


@wp.kernel
def capsule_frame(
    packed: wp.array(dtype=float),
    thickness: wp.array(dtype=float),
    a0: wp.array(dtype=wp.vec3),
    b0: wp.array(dtype=wp.vec3),
    r0: wp.array(dtype=float),
    a1: wp.array(dtype=wp.vec3),
    b1: wp.array(dtype=wp.vec3),
    r1: wp.array(dtype=float),
    swept_lower: wp.array(dtype=wp.vec3),
    swept_upper: wp.array(dtype=wp.vec3),
    lower: wp.array(dtype=wp.vec3),
    upper: wp.array(dtype=wp.vec3),
):
    """Capsule k's poses from one upload (rows of 7 floats a, b, r: the previous pose of every
    capsule, then the current ones) and its bounds padded by the thickness."""
    k = wp.tid()
    n = a0.shape[0]
    o = 7 * k
    c = 7 * (n + k)
    pa0 = wp.vec3(packed[o], packed[o + 1], packed[o + 2])
    pb0 = wp.vec3(packed[o + 3], packed[o + 4], packed[o + 5])
    pa1 = wp.vec3(packed[c], packed[c + 1], packed[c + 2])
    pb1 = wp.vec3(packed[c + 3], packed[c + 4], packed[c + 5])
    a0[k] = pa0
    b0[k] = pb0
    r0[k] = packed[o + 6]
    a1[k] = pa1
    b1[k] = pb1
    r1[k] = packed[c + 6]
    pad0 = wp.vec3(packed[o + 6] + thickness[k])
    pad1 = wp.vec3(packed[c + 6] + thickness[k])
    lo1 = wp.min(pa1, pb1) - pad1
    hi1 = wp.max(pa1, pb1) + pad1
    swept_lower[k] = wp.min(wp.min(pa0, pb0) - pad0, lo1)
    swept_upper[k] = wp.max(wp.max(pa0, pb0) + pad0, hi1)
    lower[k] = lo1
    upper[k] = hi1


@wp.kernel
def begin_frame_reset(
    flags: wp.array(dtype=wp.int32),
    penetration: wp.array(dtype=float),
    queries: wp.array(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32),
):
    """Clear the per-vertex results of the previous frame (one launch instead of four clears)."""
    i = wp.tid()
    flags[i] = 0
    penetration[i] = 0.0
    queries[i] = 0
    if i == 0:
        candidate_count[0] = 0


@wp.kernel
def to_vec3f(src: wp.array(dtype=Any), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    v = src[i]
    dst[i] = wp.vec3(float(v[0]), float(v[1]), float(v[2]))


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
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    positions: wp.array(dtype=wp.vec3),
    flags: wp.array(dtype=wp.int32),
    penetration: wp.array(dtype=float),
    cache_collider: wp.array(dtype=wp.int32),
    cache_face: wp.array(dtype=wp.int32),
    queries: wp.array(dtype=wp.int32),
):
    """One pass-1 substep for a listed vertex: step ``step_fraction`` of the way from its current
    position to its target, against the colliders at frame parameter s = slot / slots, with friction."""
    tid = wp.tid()
    if tid >= candidate_count[0]:
        return
    i = candidates[tid]
    x = positions[i]
    y = x + (target[i] - x) * step_fraction
    w = weight[i]
    if w <= 0.0:
        positions[i] = y
        return
    p, resolved, pinched, remaining, nq, collider, face = resolve_step(
        meshes, capsules, x, y, s, displacement_scale, deep, 1, 1, slot, cache_collider[i], cache_face[i]
    )
    positions[i] = y + w * (p - y)
    penetration[i] = w * remaining
    cache_collider[i] = collider
    cache_face[i] = face
    queries[i] = queries[i] + nq
    if resolved != 0:
        flags[i] = flags[i] | FLAG_PASS1
    if pinched != 0:
        flags[i] = flags[i] | FLAG_PINCHED


@wp.kernel
def pass2_resolve(
    x_prev: wp.array(dtype=Any),
    x_next: wp.array(dtype=Any),
    weight: wp.array(dtype=float),
    meshes: MeshColliders,
    capsules: CapsuleColliders,
    flags: wp.array(dtype=wp.int32),
    penetration: wp.array(dtype=float),
    cache_collider: wp.array(dtype=wp.int32),
    cache_face: wp.array(dtype=wp.int32),
    queries: wp.array(dtype=wp.int32),
):
    """Pass 2: the move of one solver iteration, x_prev -> x_next, against the colliders at the
    current frame; x_next is resolved hard, in place.  Vertices that touch nothing are not written."""
    i = wp.tid()
    w = weight[i]
    if w <= 0.0:
        penetration[i] = 0.0
        return
    v = x_next[i]
    u = x_prev[i]
    p0 = wp.vec3(float(v[0]), float(v[1]), float(v[2]))
    x = wp.vec3(float(u[0]), float(u[1]), float(u[2]))
    p, resolved, pinched, remaining, nq, collider, face = resolve_step(
        meshes, capsules, x, p0, 1.0, 0.0, 0, 0, 0, meshes.slots, cache_collider[i], cache_face[i]
    )
    penetration[i] = w * remaining
    if nq > 0:
        cache_collider[i] = collider
        cache_face[i] = face
        queries[i] = queries[i] + nq
    if wp.length_sq(p - p0) > 0.0:
        x_next[i] = type(v)(p0 + w * (p - p0))
    if resolved != 0:
        flags[i] = flags[i] | FLAG_PASS2
    if pinched != 0:
        flags[i] = flags[i] | FLAG_PINCHED


@wp.kernel
def mesh_concavity(
    points_prev: wp.array(dtype=wp.vec3),
    points_curr: wp.array(dtype=wp.vec3),
    edge_quads: wp.array(dtype=wp.vec4i),
    slots: int,
    row: int,
    concavity: wp.array(dtype=float),
):
    """Per edge of a closed mesh (face a, b, c and the far corner d of its neighbour): how far d
    rises above the plane of a, b, c, at every pose s = j / slots (points interpolated exactly as
    ``interpolate_points`` does); the maximum per pose goes to concavity[row * (slots + 1) + j].
    A closed, connected mesh with no edge rising is convex."""
    e = wp.tid()
    quad = edge_quads[e]
    for j in range(slots + 1):
        s = float(j) / float(slots)
        a = points_prev[quad[0]] * (1.0 - s) + points_curr[quad[0]] * s
        b = points_prev[quad[1]] * (1.0 - s) + points_curr[quad[1]] * s
        c = points_prev[quad[2]] * (1.0 - s) + points_curr[quad[2]] * s
        d = points_prev[quad[3]] * (1.0 - s) + points_curr[quad[3]] * s
        normal = wp.cross(b - a, c - a)
        length = wp.length(normal)
        rise = float(1.0e30)
        if length > 0.0:
            rise = wp.dot(d - a, normal) / length
        wp.atomic_max(concavity, row * (slots + 1) + j, rise)


@wp.kernel
def summarize(
    flags: wp.array(dtype=wp.int32),
    penetration: wp.array(dtype=float),
    queries: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    deepest: wp.array(dtype=float),
):
    """Frame report: counts of flagged vertices, BVH queries and the deepest remaining penetration."""
    i = wp.tid()
    f = flags[i]
    if (f & FLAG_PASS1) != 0:
        wp.atomic_add(counts, REPORT_PASS1, 1)
    if (f & FLAG_PASS2) != 0:
        wp.atomic_add(counts, REPORT_PASS2, 1)
    if (f & FLAG_PINCHED) != 0:
        wp.atomic_add(counts, REPORT_PINCHED, 1)
    if queries[i] > 0:
        wp.atomic_add(counts, REPORT_QUERIES, queries[i])
    if penetration[i] > 0.0:
        wp.atomic_max(deepest, 0, penetration[i])


for _vec in (wp.vec3f, wp.vec3d):
    wp.overload(to_vec3f, {"src": wp.array(dtype=_vec), "dst": wp.array(dtype=wp.vec3)})
    wp.overload(pass2_resolve, {"x_prev": wp.array(dtype=_vec), "x_next": wp.array(dtype=_vec)})
del _vec
