"""What every collision kernel shares: the collider tables, a vertex's history with a collider, the
per-vertex collision records and the narrow phase's result (``wp.struct``), the poses a collider is
read at, and a step's tolerance.

The tables are device arrays updated in place per frame, so a kernel receives the same struct
every frame; the pose helpers are the one place where a collider's frame at a frame parameter s is
defined, for the narrow phase, capture and the frame set-up alike.
"""

import warp as wp


@wp.struct
class MeshColliders:
    """Triangle-mesh colliders, one entry per collider (device arrays, updated in place per frame).

    ``ids`` are the meshes at the end of the current step; ``prev_ids`` the meshes at its start
    (a second BVH for colliders whose points move this frame, the same one for the others);
    ``swept_ids`` BVHs over the faces' boxes swept over the current step (colliders whose points
    move this frame; 0 for the others), the broad phase of their continuous test."""

    count: int
    ids: wp.array(dtype=wp.uint64)
    prev_ids: wp.array(dtype=wp.uint64)
    swept_ids: wp.array(dtype=wp.uint64)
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
    # (xyz, 1) when every point moves by the same xyz over the frame (up to 1e-3 of the thickness):
    # the collider translates, and a step's start carried by it sees the relative motion exactly;
    # (0, 0, 0, 0) otherwise.
    translation: wp.array(dtype=wp.vec4)
    # Largest concavity (how far a face's neighbour rises above its plane) at each pose s = j / slots,
    # j = 0..slots, row per collider; +inf for meshes that are not one closed component.
    concavity: wp.array(dtype=float)
    slots: int
    # The faces across each face's edges (CollisionModel.face_neighbors), collider c's from face_first[c].
    face_neighbors: wp.array(dtype=wp.vec3i)
    face_first: wp.array(dtype=wp.int32)


@wp.struct
class CapsuleColliders:
    """Analytic capsules (a sphere is a capsule of half length 0); their transforms are in ColliderTransforms."""

    count: int
    thickness: wp.array(dtype=float)
    friction_static: wp.array(dtype=float)
    friction_kinetic: wp.array(dtype=float)
    swept_lower: wp.array(dtype=wp.vec3)
    swept_upper: wp.array(dtype=wp.vec3)
    lower: wp.array(dtype=wp.vec3)
    upper: wp.array(dtype=wp.vec3)


@wp.struct
class ColliderTransforms:
    """Each collider's transform (its local space in world space) at the previous (0) and current
    (1) pose (kept apart from the collider structs, which the broad phase passes around often).

    Few arrays on purpose: a CPU kernel copies its arguments per thread.
    Mesh collider c: ``mesh_rigid`` 1 if moved by a similarity transform (its BVH then holds its
    local points, never refitted, and a step is tested in its local space at the step's two times:
    positions and scales interpolated linearly, rotations by slerp); 0 if moved by its points (an
    identity transform).  Capsule k: center, rotation taking +z to its axis, half length along z, radius."""

    mesh_rigid: wp.array(dtype=wp.int32)
    mesh_transform0: wp.array(dtype=wp.transform)
    mesh_transform1: wp.array(dtype=wp.transform)
    mesh_scale: wp.array(dtype=wp.vec2)  # (previous, current)
    capsule_transform0: wp.array(dtype=wp.transform)
    capsule_transform1: wp.array(dtype=wp.transform)
    capsule_shape: wp.array(dtype=wp.vec4)  # (half length, radius) previous, then current


@wp.struct
class History:
    """What a vertex last knew of one collider: the side it was on (closed: 1 = outside; open: +1/-1
    the side of the sheet; 0 unknown), the face it was last near (-1: none) and, for a capsule, the
    direction it was on in the capsule's local space."""

    side: wp.int32
    face: wp.int32
    normal: wp.vec3


@wp.struct
class CollisionRecords:
    """What the collision passes record per skin vertex i (device arrays, sized once).

    Per vertex: ``flags`` (FLAG_PASS1 | FLAG_PASS2 | FLAG_PINCHED of ``collision``, cleared per
    frame), ``penetration`` (remaining penetration past the thickness after the last pass),
    ``queries`` (BVH queries this frame), and the contact cache ``cache_collider`` /
    ``cache_face``: the mesh collider and face of its last contact or nearest face (-1: none),
    which lets a convex collider decide most steps without a BVH query (topology is fixed, so it
    stays meaningful across frames; every use re-checks it against the current pose), and
    ``input_normal``: the surface normal of the skin's input at the vertex (area-weighted, not
    unit; zero where the skin's faces are not known), written by each pass 1 for its capture.

    Per vertex and collider c, row i * colliders + c: ``history`` (what the vertex last knew of
    the collider, kept across frames), ``captured`` (1 while the collider captures the vertex, 0
    not, -1 undecided: decided by each pass 1, read by the passes 2 after it; see
    ``friction.contact_tangential``) and ``capture_direction`` (the direction a captured vertex is
    held along, in the collider's local space; zero: none; kept across frames)."""

    flags: wp.array(dtype=wp.int32)
    penetration: wp.array(dtype=float)
    queries: wp.array(dtype=wp.int32)
    cache_collider: wp.array(dtype=wp.int32)
    cache_face: wp.array(dtype=wp.int32)
    input_normal: wp.array(dtype=wp.vec3)
    history: wp.array(dtype=History)
    captured: wp.array(dtype=wp.int32)
    capture_direction: wp.array(dtype=wp.vec3)


@wp.struct
class Pose:
    """A similarity transform: world = position + scale * rotate(rotation, local)."""

    position: wp.vec3
    rotation: wp.quat
    scale: float


@wp.struct
class Contact:
    """One vertex step against one collider (the narrow phase's result).

    point: resolved end; normal: unit contact normal on the vertex's side; anchor: where the contact
    began, carried with the surface (for friction); hit: 1 if in contact; queries: BVH queries made;
    face: contact face, else the nearest face within reach (-1: none; meshes only).  The vertex's
    history with this collider, to be stored when ``record`` is 1: side (closed: 1 outside; open:
    +1/-1 the side of the sheet, 0 unknown), face, and normal (the direction it was on, in the
    capsule's local space)."""

    point: wp.vec3
    normal: wp.vec3
    anchor: wp.vec3
    hit: int
    queries: int
    face: int
    record: int
    side: int
    history_normal: wp.vec3


@wp.func
def no_contact(x: wp.vec3, p: wp.vec3, queries: int, face: int):
    c = Contact()
    c.point = p
    c.normal = wp.vec3(0.0)
    c.anchor = x
    c.hit = 0
    c.queries = queries
    c.face = face
    c.record = 0
    c.side = 0
    c.history_normal = wp.vec3(0.0)
    return c


@wp.func
def contact_at(q: wp.vec3, n: wp.vec3, anchor: wp.vec3, queries: int, face: int, side: int):
    c = no_contact(anchor, q, queries, face)
    c.normal = n
    c.hit = 1
    c.record = 1
    c.side = side
    c.history_normal = n
    return c


@wp.func
def pose_between(position0: wp.vec3, rotation0: wp.quat, scale0: float, position1: wp.vec3, rotation1: wp.quat,
                 scale1: float, s: float):
    """The pose at frame parameter s (s = 0 and 1 give the end poses exactly)."""
    pose = Pose()
    pose.position = position1
    pose.rotation = rotation1
    pose.scale = scale1
    if s == 0.0:
        pose.position = position0
        pose.rotation = rotation0
        pose.scale = scale0
    elif s != 1.0:
        pose.position = position0 * (1.0 - s) + position1 * s
        pose.rotation = wp.quat_slerp(rotation0, rotation1, s)
        pose.scale = scale0 * (1.0 - s) + scale1 * s
    return pose


@wp.func
def to_local(pose: Pose, x: wp.vec3):
    return wp.quat_rotate_inv(pose.rotation, x - pose.position) / pose.scale


@wp.func
def to_world(pose: Pose, x: wp.vec3):
    return pose.position + wp.quat_rotate(pose.rotation, x) * pose.scale


@wp.func
def contact_to_world(c: Contact, pose: Pose):
    """A contact found in a collider's frame, in world space at that frame's pose."""
    w = c
    w.point = to_world(pose, c.point)
    w.anchor = to_world(pose, c.anchor)
    w.normal = wp.quat_rotate(pose.rotation, c.normal)
    return w


@wp.func
def mesh_pose(transforms: ColliderTransforms, c: int, s: float):
    """Pose of mesh collider c at frame parameter s: its transform if rigid, else the identity
    (a collider moved by its points is tested in world space)."""
    if transforms.mesh_rigid[c] == 0:
        identity = Pose()
        identity.position = wp.vec3(0.0)
        identity.rotation = wp.quat_identity()
        identity.scale = 1.0
        return identity
    f0 = transforms.mesh_transform0[c]
    f1 = transforms.mesh_transform1[c]
    scale = transforms.mesh_scale[c]
    return pose_between(wp.transform_get_translation(f0), wp.transform_get_rotation(f0), scale[0],
                        wp.transform_get_translation(f1), wp.transform_get_rotation(f1), scale[1], s)


@wp.func
def capsule_pose(transforms: ColliderTransforms, k: int, s: float):
    f0 = transforms.capsule_transform0[k]
    f1 = transforms.capsule_transform1[k]
    return pose_between(wp.transform_get_translation(f0), wp.transform_get_rotation(f0), 1.0,
                        wp.transform_get_translation(f1), wp.transform_get_rotation(f1), 1.0, s)


@wp.func
def capsule_shape_at(transforms: ColliderTransforms, k: int, s: float):
    """(half length, radius) of capsule k at frame parameter s, interpolated linearly."""
    shape = transforms.capsule_shape[k]
    return shape[0] * (1.0 - s) + shape[2] * s, shape[1] * (1.0 - s) + shape[3] * s


@wp.func
def collider_settings(meshes: MeshColliders, capsules: CapsuleColliders, c: int):
    """(thickness, mu_static, mu_kinetic) of collider c."""
    if c < meshes.count:
        return wp.vec3(meshes.thickness[c], meshes.friction_static[c], meshes.friction_kinetic[c])
    k = c - meshes.count
    return wp.vec3(capsules.thickness[k], capsules.friction_static[k], capsules.friction_kinetic[k])


@wp.func
def rotation_between(u: wp.vec3, v: wp.vec3):
    """The shortest rotation taking unit vector u to unit vector v."""
    d = wp.dot(u, v)
    if d < -0.999999:
        return wp.quat_from_axis_angle(any_perpendicular(u), wp.pi)
    axis = wp.cross(u, v)
    return wp.normalize(wp.quat(axis[0], axis[1], axis[2], 1.0 + d))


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
def step_tolerance(thickness: float, p: wp.vec3):
    """Corrections below this count as converged: a small fraction of the thickness, but never below
    the float32 resolution of the coordinates."""
    scale = wp.max(wp.max(wp.abs(p[0]), wp.abs(p[1])), wp.max(wp.abs(p[2]), 1.0))
    return 1.0e-4 * thickness + 2.0e-6 * scale
