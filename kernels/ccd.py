"""Continuous collision of a skin vertex with a mesh collider moved by its points (deforming, not
a transform): vertex against moving triangle by additive CCD with the thickness (Li, Kaufman and
Jiang 2021), behind a broad phase over the faces' boxes swept over the step.

A collider moved by a transform never needs this (its step is tested in its local space, where it
is still; ``narrow_phase``), nor does one whose points all translate (the step's start is carried
with them); ``narrow_phase.mesh_contact`` calls ``moving_mesh_crossing`` for the rest.  The
closest point on a triangle lives here as the distance the advancement steps by.
"""

import warp as wp

from .collision_types import contact_at, no_contact, step_tolerance

#: Conservative-advancement iterations of the additive CCD per vertex-triangle pair (a pair passing
#: close by a fast-moving face needs a few dozen; one left undecided counts as a contact).
CCD_ITERATIONS = wp.constant(64)


@wp.func
def closest_on_triangle(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Barycentric weights (wa, wb, wc) of the point of triangle a, b, c closest to p (Ericson,
    Real-Time Collision Detection, 5.1.5); degenerate triangles give a point of an edge."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec3(0.0, 1.0, 0.0)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return wp.vec3(1.0 - t, t, 0.0)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec3(0.0, 0.0, 1.0)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return wp.vec3(1.0 - t, 0.0, t)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3(0.0, 1.0 - t, t)
    denom = va + vb + vc
    if denom <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0)
    v = vb / denom
    w = vc / denom
    return wp.vec3(1.0 - v - w, v, w)


@wp.func
def triangle_distance(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    w = closest_on_triangle(p, a, b, c)
    return wp.length(p - (w[0] * a + w[1] * b + w[2] * c))


@wp.func
def ccd_reach(dp: wp.vec3, da: wp.vec3, db: wp.vec3, dc: wp.vec3):
    """How much the distance between a point and a triangle can change over a step, for the
    point's displacement dp and the corners' da, db, dc (Li et al. 2021: the displacements less
    their mean, which leaves the relative motion as it is)."""
    mean = 0.25 * (dp + da + db + dc)
    return wp.length(dp - mean) + wp.max(wp.length(da - mean), wp.max(wp.length(db - mean), wp.length(dc - mean)))


@wp.func
def ccd_first_time(d: float, thickness: float, reach: float, tolerance: float):
    """The first iterate of ``additive_ccd`` from the start distance d, before which it reports no
    contact: 0 for a start within the thickness (up to ``tolerance``), above 1 for none in the step."""
    if d <= thickness + tolerance:
        return 0.0
    if reach <= 0.0:
        return 2.0
    return 0.9 * (d * d - thickness * thickness) / ((d + thickness) * reach)


@wp.func
def additive_ccd(
    p0: wp.vec3, a0: wp.vec3, b0: wp.vec3, c0: wp.vec3, dp: wp.vec3, da: wp.vec3, db: wp.vec3, dc: wp.vec3,
    thickness: float, t_max: float,
):
    """Earliest time in [0, t_max] at which the point p0 + t dp comes within ``thickness`` of the
    triangle a0 + t da, b0 + t db, c0 + t dc, or -1 (additive CCD, Li, Kaufman and Jiang 2021,
    Algorithm 1: conservative advancement by a lower bound of the time to close the gap, which
    stops with a small part of the gap left, so the reported time never passes the contact).
    A start within ``step_tolerance`` of the thickness is a contact at 0 (a vertex left on the
    offset surface by the previous step, which the advancement would approach in ever smaller steps).

    The distance at the end bounds the search from the other side: no contact after
    1 - (d(1) - thickness) / reach.  ``t_max`` <= 1 only cuts the search short: the iterates are
    those of t_max = 1, and the search stops as soon as the time it would report is known to lie
    past t_max (a pair that cannot beat an earlier contact costs little)."""
    reach = ccd_reach(dp, da, db, dc)
    d = triangle_distance(p0, a0, b0, c0)
    step = ccd_first_time(d, thickness, reach, step_tolerance(thickness, p0))
    if step == 0.0:
        return 0.0
    # (the paper leaves 10 % of the initial gap, enough for a step-size bound; a contact point needs
    # the time to within a small fraction of the thickness, which costs a few more iterations)
    gap_left = wp.min(0.1 * (d * d - thickness * thickness) / (d + thickness), 0.05 * thickness)
    t = float(0.0)
    last = float(1.0)  # no contact after this
    for k in range(CCD_ITERATIONS):
        u = t + step
        if u > last:
            return -1.0  # (the step is a lower bound of the time to contact: none within the step)
        # What this search reports from here on is at least t, or u while t is still 0 (a contact
        # is reported at an iterate after the first).
        if t > t_max or (t == 0.0 and u > t_max):
            return -1.0
        if k == 0:
            end = triangle_distance(p0 + dp, a0 + da, b0 + db, c0 + dc)
            if end > thickness:
                last = 1.0 - (end - thickness) / reach
                if u > last:
                    return -1.0
        d = triangle_distance(p0 + u * dp, a0 + u * da, b0 + u * db, c0 + u * dc)
        if t > 0.0 and (d * d - thickness * thickness) / (d + thickness) < gap_left:
            return t
        t = u
        step = 0.9 * (d * d - thickness * thickness) / ((d + thickness) * reach)
    if t > t_max:
        return -1.0
    return t  # (not converged: contact assumed here, which is conservative)


@wp.func
def face_points(mesh: wp.uint64, face: int):
    """The three corners of a mesh face at the mesh's current points."""
    m = wp.mesh_get(mesh)
    return m.points[m.indices[3 * face]], m.points[m.indices[3 * face + 1]], m.points[m.indices[3 * face + 2]]


@wp.func
def moving_face_first_time(mesh: wp.uint64, mesh_prev: wp.uint64, face: int, thickness: float, x: wp.vec3,
                           p: wp.vec3):
    """The earliest time at which ``additive_ccd`` could report a contact of the step x -> p with
    one face moving from its ``mesh_prev`` to its ``mesh`` pose (``ccd_first_time``; above 1: none in
    the step): one distance."""
    a1, b1, c1 = face_points(mesh, face)
    a0, b0, c0 = face_points(mesh_prev, face)
    return ccd_first_time(triangle_distance(x, a0, b0, c0), thickness, ccd_reach(p - x, a1 - a0, b1 - b0, c1 - c0),
                          step_tolerance(thickness, x))


@wp.func
def moving_face_contact(mesh: wp.uint64, mesh_prev: wp.uint64, face: int, closed: int, thickness: float,
                        x: wp.vec3, p: wp.vec3, history_side: int, t_max: float):
    """The step x -> p against one face moving from its ``mesh_prev`` to its ``mesh`` pose: (time of
    the contact, closing speed, Contact), the time -1 when the face is not touched by t_max or is
    touched without needing a correction (see ``moving_mesh_crossing``)."""
    none = no_contact(x, p, 0, -1)
    a1, b1, c1 = face_points(mesh, face)
    a0, b0, c0 = face_points(mesh_prev, face)
    t = additive_ccd(x, a0, b0, c0, p - x, a1 - a0, b1 - b0, c1 - c0, thickness, t_max)
    if t < 0.0:
        return -1.0, 0.0, none
    at = x + t * (p - x)
    ta = a0 + t * (a1 - a0)
    tb = b0 + t * (b1 - b0)
    tc = c0 + t * (c1 - c0)
    w = closest_on_triangle(at, ta, tb, tc)
    normal_t = wp.cross(tb - ta, tc - ta)
    normal = wp.cross(b1 - a1, c1 - a1)
    if wp.length(normal) <= 0.0 or wp.length(normal_t) <= 0.0:
        return -1.0, 0.0, none
    normal = wp.normalize(normal)
    side = int(1)
    if wp.dot(at - (w[0] * ta + w[1] * tb + w[2] * tc), normal_t) < 0.0:
        side = -1
    if closed == 0 and history_side != 0:
        side = history_side
    if side < 0:
        normal = -normal
    if closed != 0 and side < 0:
        return -1.0, 0.0, none  # the back of a closed collider's face: leaving it
    relative = (p - x) - (w[0] * (a1 - a0) + w[1] * (b1 - b0) + w[2] * (c1 - c0))
    closing = -wp.dot(relative, normal)
    # At the end pose: behind the face's plane (through it) or within the thickness of the face
    # itself: onto its offset plane (frictionless, the move keeps its tangential part), which
    # also clears the face itself; else it was touched in passing and is clear.
    height = wp.dot(p - a1, normal)
    if height >= 0.0 and triangle_distance(p, a1, b1, c1) >= thickness:
        return -1.0, 0.0, none
    q = p + (thickness - height) * normal
    # (the touched point, carried with the face to the end pose, in front of it)
    anchor = w[0] * a1 + w[1] * b1 + w[2] * c1 + thickness * normal
    return t, closing, contact_at(q, normal, anchor, 1, face, side)


@wp.func
def moving_mesh_crossing(mesh: wp.uint64, mesh_prev: wp.uint64, swept: wp.uint64, closed: int, thickness: float,
                         x: wp.vec3, p: wp.vec3, history_side: int):
    """Continuous collision of the vertex step x -> p with the triangles of a mesh moving linearly
    from ``mesh_prev`` (the step's start pose) to ``mesh`` (its end pose).

    The earliest contact that needs a correction wins (of faces touched at the same time, already
    touching at the start or at a shared edge, the one the vertex closes on fastest: the face it is
    pushed by, not one it slides along): the end goes onto that face's offset plane at the end
    pose, on the side the vertex touched it from, and the anchor is the touched point carried to
    the end pose.  An open collider's vertex with a history keeps its side of the sheet (near a
    sheet's border the touched side is ill-defined).  Returns a Contact (hit 0: none).

    Broad phase: the step's box grown by the thickness against the faces' boxes swept over the
    step (``swept``, a BVH; a face that comes within the thickness of the vertex during the step
    overlaps it, as the point and the face stay inside their boxes); per face found, the earliest
    time its CCD could report (one distance).  Narrow phase: additive CCD on the face
    of the earliest such time, then, only where another face's time does not lie past that
    contact (a tie, or no contact), on the others, each searched only up to the best contact so
    far.  Usually one face runs the CCD and the others cost a distance each."""
    step_lo = wp.min(x, p) - wp.vec3(thickness)
    step_hi = wp.max(x, p) + wp.vec3(thickness)
    first_face = int(-1)
    first = float(2.0)
    second = float(2.0)  # the earliest time of the faces other than first_face
    query = wp.bvh_query_aabb(swept, step_lo, step_hi)
    face = int(0)
    while wp.bvh_query_next(query, face):
        u = moving_face_first_time(mesh, mesh_prev, face, thickness, x, p)
        if u < first:
            second = first
            first = u
            first_face = face
        elif u < second:
            second = u
    best = no_contact(x, p, 1, -1)
    best_t = float(2.0)
    best_closing = float(0.0)
    if first <= 1.0:
        t, closing, c = moving_face_contact(mesh, mesh_prev, first_face, closed, thickness, x, p, history_side, 1.0)
        if t >= 0.0:
            best = c
            best_t = t
            best_closing = closing
    if second <= wp.min(best_t, 1.0):
        query = wp.bvh_query_aabb(swept, step_lo, step_hi)
        while wp.bvh_query_next(query, face):
            t_max = wp.min(best_t, 1.0)
            if face == first_face or moving_face_first_time(mesh, mesh_prev, face, thickness, x, p) > t_max:
                continue
            t, closing, c = moving_face_contact(mesh, mesh_prev, face, closed, thickness, x, p, history_side, t_max)
            if t < 0.0 or t > best_t or (t == best_t and closing <= best_closing):
                continue
            best = c
            best_t = t
            best_closing = closing
    return best
