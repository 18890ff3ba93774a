"""Narrow phase: one step of a skin vertex against one collider, in the collider's local space.

The step starts at ``x`` (against the collider's pose at the start of the step) and wants to end
at ``p`` (against the pose at its end), and is continuous either way:

- a collider moved by a transform (every capsule and sphere; a rigid mesh) is still in its local
  space: x is taken there at the start's pose and p at the end's, and the segment between them is
  tested against the local shape or BVH, which is exact for the interpolated rigid motion however
  fast it is (a rigid mesh's BVH is built once and never refitted);
- a mesh moved by its points is tested vertex against moving triangle (``ccd``).

Each vertex keeps a history per collider (the side and face it was last on), so that a step found
starting inside, or ending inside, leaves through where it came from rather than through the
nearest face.  A collider's *thickness* is the contact offset: a resolved vertex ends at least
that far outside a closed collider, or on the side it came from of an open one.  The result is a
``Contact`` whose anchor (where the contact began, carried with the surface) feeds friction.
"""

import warp as wp

from .ccd import face_points, moving_mesh_crossing
from .collision_types import History, any_perpendicular, contact_at, no_contact

#: A step starting within this many thicknesses of the surface is already in contact: its friction
#: anchor is its start.  (Static friction leaves a vertex on the contact's tangent plane, which over
#: a curved surface lies a little outside the thickness layer; without the slack the next step
#: would approach anew and the vertex would creep over the surface by a fraction of each step.)
ANCHOR_SLACK = wp.constant(1.5)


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
    thickness layer in front of it (start itself when it began within ANCHOR_SLACK of it)."""
    approach = -wp.dot(seg, n)
    t = t_hit
    if approach > 0.0:
        t = t_hit - thickness / approach
        if t_hit * approach <= ANCHOR_SLACK * thickness:
            t = 0.0
        t = wp.max(t, 0.0)
    return start + t * seg


@wp.func
def layer_entry(start: wp.vec3, seg: wp.vec3, surface: wp.vec3, n: wp.vec3, thickness: float):
    """Where the step start + t seg, ending inside the thickness layer over the surface point
    ``surface`` (normal n), crossed into it (start itself when it began within ANCHOR_SLACK of the
    surface): the friction anchor, so that it does not depend on how the motion is cut into steps."""
    above = wp.dot(start - surface, n) - thickness
    approach = -wp.dot(seg, n)
    if above <= (ANCHOR_SLACK - 1.0) * thickness or approach <= 0.0:
        return start
    return start + wp.min(above / approach, 1.0) * seg


@wp.func
def closest_on_segment(a: wp.vec3, b: wp.vec3, p: wp.vec3):
    """Parameter in [0, 1] of the point of segment a-b closest to p."""
    ab = b - a
    ab2 = wp.dot(ab, ab)
    if ab2 <= 0.0:
        return 0.0
    return wp.clamp(wp.dot(p - a, ab) / ab2, 0.0, 1.0)


@wp.func
def history_face_push(mesh: wp.uint64, face: int, thickness: float, p: wp.vec3):
    """p taken out along the history face: onto the plane of ``face`` (outward normal) plus the
    thickness.  Returns (1 if p's foot lies on the face, the point, the normal)."""
    a, n, b, c, ok = face_plane(mesh, face)
    h = wp.dot(p - a, n)
    if ok == 0:
        return 0, p, n
    u, v, inside = barycentric_inside(a, b, c, p - h * n)
    slack = -1.0e-3
    if u < slack or v < slack or 1.0 - u - v < slack:
        return 0, p, n
    return 1, p + (thickness - h) * n, n


@wp.func
def mesh_contact(
    mesh: wp.uint64,
    mesh_prev: wp.uint64,
    swept: wp.uint64,
    closed: int,
    thickness: float,
    motion: float,
    deep_reach: float,
    face_reach: float,
    x: wp.vec3,
    p: wp.vec3,
    history: History,
    shift: wp.vec4,
):
    """Resolve the step x -> p against a mesh collider that moves by at most ``motion`` over the step
    (0 in the collider's local space, where a rigid collider is still).  ``shift``: (xyz, 1) when the
    collider only translates, by xyz over the step: the step's start is then carried by it, which
    makes the relative motion exact without the vertex-triangle test.

    The anchor of the returned Contact is where the contact began, carried with the surface: the
    start of a step that ends inside the thickness layer, or where a crossing step entered the
    layer.  ``face`` is the contact face, else the face nearest to p within ``face_reach`` (-1 if
    none): a cache for ``convex_face_contact``.

    ``history`` (the side and face the vertex was last on): a closed collider's vertex known to be
    outside that is found inside, at the start of its step or at its end, is taken out through its
    history face rather than through the nearest one (which, past the middle of the collider, is on
    the far side); an open collider's vertex is kept on its history side of the sheet."""
    queries = int(0)
    # Nothing farther than this from x can be reached during the step.
    reach = wp.length(p - x) + motion + thickness * 1.001
    start = x
    known_outside = closed != 0 and history.side > 0 and history.face >= 0
    still = motion <= 0.0
    if motion > 0.0 and shift[3] > 0.0:
        start = x + wp.vec3(shift[0], shift[1], shift[2])
        still = True
    if not still:
        # Moving points: vertex-triangle continuous collision against the moving faces.
        moving = moving_mesh_crossing(mesh, mesh_prev, swept, closed, thickness, x, p, history.side)
        queries += 1
        if moving.hit != 0:
            return moving

    # Crossing test, first: a crossing needs no closest point.  A segment ending exactly on a face
    # is not reported at t = 1, hence the slack of half a thickness past the end.  The end goes onto
    # the hit face's plane (its contact point is the foot of p there) plus the thickness:
    # frictionless, the move keeps its tangential part; friction is applied on top.  Every point of
    # the slackened segment lies within ``reach`` of p, so a crossing is found exactly when the
    # closest-point query below would find a face.
    seg = p - start
    seg_length = wp.length(seg)
    if seg_length > 0.0 and still:
        ray = wp.mesh_query_ray(mesh, start, seg, 1.0 + 0.5 * thickness / seg_length)
        queries += 1
        if ray.result:
            front = wp.dot(seg, ray.normal) < 0.0
            if front or closed == 0:
                n = ray.normal
                side = int(1)
                if not front:
                    n = -n
                    side = -1
                hit = start + ray.t * seg
                q = p + (thickness - wp.dot(p - hit, n)) * n
                return contact_at(q, n, entry_point(start, seg, ray.t, n, thickness), queries, ray.face, side)
            # A closed collider's back face first: the step starts inside (on the surface, up to
            # rounding).  Known to be outside and moving inward through its history face: it is
            # stopped there.  (Otherwise it is leaving, or deep inside with no history.)
            if known_outside:
                on_face, start_out, n = history_face_push(mesh, history.face, thickness, start)
                if on_face != 0 and wp.dot(seg, n) < 0.0:
                    # p onto the face's offset plane (which passes through start_out)
                    return contact_at(p + wp.dot(start_out - p, n) * n, n, start, queries, history.face, 1)

    if closed != 0:
        reach = wp.max(reach, deep_reach)
    # A wider query costs about the same and finds a face to cache; contacts still need ``reach``.
    if not still:
        face_reach = 0.0
    query = wp.mesh_query_point_sign_normal(mesh, p, wp.max(reach, face_reach))
    queries += 1
    if not query.result:
        return no_contact(start, p, queries, -1)
    closest = wp.mesh_eval_position(mesh, query.face, query.u, query.v)
    offset = p - closest
    dist = wp.length(offset)
    inside = closed != 0 and query.sign < 0.0
    sign = int(1)
    if closed == 0 and query.sign < 0.0:
        sign = -1
    if inside and known_outside:
        on_face, q, n = history_face_push(mesh, history.face, thickness, p)
        if on_face != 0:
            return contact_at(q, n, start, queries, history.face, 1)
    if dist >= reach or (not inside and dist >= thickness):
        c = no_contact(start, p, queries, query.face)
        if dist < reach and not inside:
            # Near and outside (or on one side of a sheet): what the history keeps.
            c.record = 1
            c.side = sign
        return c
    # An open collider's vertex on the other side than its history (a crossing too close to see
    # within the thickness) goes back to its side.
    flip = closed == 0 and history.side != 0 and sign != history.side
    if dist > 1.0e-6 * thickness:
        n = offset / dist
        if inside or flip:
            n = -n
    else:
        # On the surface: the face normal, to the pseudo-normal side (always outward when closed).
        n = wp.mesh_eval_face_normal(mesh, query.face)
        if closed == 0 and (query.sign < 0.0) != flip:
            n = -n
    if flip:
        sign = history.side
    return contact_at(closest + thickness * n, n, layer_entry(start, seg, closest, n, thickness), queries, query.face, sign)


@wp.func
def face_plane(mesh: wp.uint64, face: int):
    """(first corner, unit normal, corners b and c, 1 if the face is not degenerate) of a mesh face
    at the mesh's current points."""
    a, b, c = face_points(mesh, face)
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
def convex_face_contact(mesh: wp.uint64, face: int, thickness: float, x: wp.vec3, p: wp.vec3):
    """``mesh_contact`` for a convex collider still during the step (in its local space, or not
    moving), from one cached face, without BVH queries.

    A convex collider lies behind the plane of each of its faces.  So a step that stays in front of
    the face's plane by the thickness touches nothing, and a step whose foot (proximity) or plane
    crossing (crossing) lies on the face has that face as its contact: the result is the one the
    queries would give.  Returns (decided, resolved end, normal, anchor, hit); decided = 0 when the
    face proves nothing (the caller then queries the BVH)."""
    zero = wp.vec3(0.0)
    start = x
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
    return 1, p + (thickness - hp) * n, n, layer_entry(start, seg, p - hp * n, n, thickness), 1


@wp.func
def capsule_contact(half: float, radius: float, thickness: float, x: wp.vec3, p: wp.vec3, history: History):
    """Resolve the step x -> p in the frame of a capsule still along z, from (0, 0, -half) to
    (0, 0, half): the step is the vertex's move relative to the capsule, so this is exact for the
    capsule's interpolated rigid motion however fast it is.  Same rules as ``mesh_contact``: the
    crossing test is against the capsule itself, the proximity test against its offset surface
    (radius + thickness).  A vertex known to be outside (history) that starts inside (the capsule
    grew onto it) leaves along the direction it was last on, not toward the nearest surface."""
    a = wp.vec3(0.0, 0.0, -half)
    b = wp.vec3(0.0, 0.0, half)
    offset_radius = radius + thickness
    start = x

    start_axis = a + closest_on_segment(a, b, start) * (b - a)
    if wp.length(start - start_axis) > radius:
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
            q = p + (thickness - wp.dot(p - hit, n)) * n
            return contact_at(q, n, entry_point(start, p - start, hit_t, n, thickness), 0, -1, 1)

    axis_point = a + closest_on_segment(a, b, p) * (b - a)
    offset = p - axis_point
    dist = wp.length(offset)
    if dist >= offset_radius:
        c = no_contact(start, p, 0, -1)
        c.record = 1
        c.side = 1
        c.history_normal = offset / dist
        return c
    if history.side > 0 and wp.length(start - start_axis) <= radius:
        # Out along the history direction: where the ray from p along it leaves the offset capsule.
        far = p + history.normal * (wp.length(p) + half + offset_radius + 1.0)
        t = capsule_entry(far, p - far, a, b, offset_radius)
        if t >= 0.0:
            q = far + t * (p - far)
            n = wp.normalize(q - (a + closest_on_segment(a, b, q) * (b - a)))
            return contact_at(q, n, start, 0, -1, 1)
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
    return contact_at(axis_point + offset_radius * n, n, layer_entry(start, p - start, axis_point + radius * n, n, thickness),
                      0, -1, 1)
