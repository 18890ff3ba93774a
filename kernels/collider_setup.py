"""Per-frame set-up of the colliders on the device, before either collision pass runs.

Once per frame (or per pass-1 step, for a BVH posed between the frame's two poses), from the
colliders' two poses: a deforming mesh's points at a frame parameter and its faces' swept boxes
(the CCD broad phase), each mesh's motion, translation, bounds and concavity per pose slot, the
capsules' and rigid meshes' transforms and bounds; and the resets of the per-vertex records.  These
kernels fill the tables of ``collision_types`` that the passes (``collision``) read.
"""

import warp as wp

from .collision_types import (
    CapsuleColliders,
    ColliderTransforms,
    CollisionRecords,
    History,
    MeshColliders,
    Pose,
    rotation_between,
    to_world,
)


@wp.kernel
def interpolate_points(
    points_prev: wp.array(dtype=wp.vec3), points_curr: wp.array(dtype=wp.vec3), s: float, out: wp.array(dtype=wp.vec3)
):
    """Collider points at frame parameter s (s = 1 gives points_curr exactly)."""
    i = wp.tid()
    out[i] = points_prev[i] * (1.0 - s) + points_curr[i] * s


@wp.kernel
def face_swept_bounds(
    points_prev: wp.array(dtype=wp.vec3),
    points_curr: wp.array(dtype=wp.vec3),
    indices: wp.array(dtype=wp.int32),
    lower: wp.array(dtype=wp.vec3),
    upper: wp.array(dtype=wp.vec3),
):
    """Per face of a mesh collider moved by its points: its box over a step (both poses' corners;
    the points move linearly in between)."""
    f = wp.tid()
    a0 = points_prev[indices[3 * f]]
    b0 = points_prev[indices[3 * f + 1]]
    c0 = points_prev[indices[3 * f + 2]]
    a1 = points_curr[indices[3 * f]]
    b1 = points_curr[indices[3 * f + 1]]
    c1 = points_curr[indices[3 * f + 2]]
    lower[f] = wp.min(wp.min(wp.min(a0, b0), c0), wp.min(wp.min(a1, b1), c1))
    upper[f] = wp.max(wp.max(wp.max(a0, b0), c0), wp.max(wp.max(a1, b1), c1))


@wp.kernel
def mesh_frame_reset(
    meshes: MeshColliders,
    k: int,
    concavity_init: float,
    step_lower: wp.array(dtype=wp.vec3),
    step_upper: wp.array(dtype=wp.vec3),
):
    """Empty reductions of mesh collider ``k`` before ``mesh_frame_motion`` and ``mesh_concavity``
    (``step_lower`` / ``step_upper``: the bounds of its points' displacements)."""
    big = 1.0e30
    meshes.motion[k] = 0.0
    step_lower[k] = wp.vec3(big)
    step_upper[k] = wp.vec3(-big)
    meshes.swept_lower[k] = wp.vec3(big)
    meshes.swept_upper[k] = wp.vec3(-big)
    meshes.lower[k] = wp.vec3(big)
    meshes.upper[k] = wp.vec3(-big)
    for j in range(meshes.slots + 1):
        meshes.concavity[k * (meshes.slots + 1) + j] = concavity_init


@wp.kernel
def mesh_frame_motion(
    points_prev: wp.array(dtype=wp.vec3),
    points_curr: wp.array(dtype=wp.vec3),
    meshes: MeshColliders,
    k: int,
    step_lower: wp.array(dtype=wp.vec3),
    step_upper: wp.array(dtype=wp.vec3),
):
    """Per collider point: the reductions of mesh collider ``k`` (largest squared displacement over
    the frame and the displacements' bounds, bounds over both poses and at the current pose;
    unpadded)."""
    i = wp.tid()
    p0 = points_prev[i]
    p1 = points_curr[i]
    step = p1 - p0
    wp.atomic_max(meshes.motion, k, wp.length_sq(step))
    wp.atomic_min(step_lower, k, step)
    wp.atomic_max(step_upper, k, step)
    wp.atomic_min(meshes.swept_lower, k, wp.min(p0, p1))
    wp.atomic_max(meshes.swept_upper, k, wp.max(p0, p1))
    wp.atomic_min(meshes.lower, k, p1)
    wp.atomic_max(meshes.upper, k, p1)


@wp.kernel
def mesh_frame_bounds(
    meshes: MeshColliders,
    k: int,
    step_lower: wp.array(dtype=wp.vec3),
    step_upper: wp.array(dtype=wp.vec3),
):
    """Finish the reductions of ``mesh_frame_motion``: motion as a length, bounds padded by the
    thickness, the deep-inside reach (current diagonal plus twice the thickness), and whether the
    points all moved by one translation."""
    thickness = meshes.thickness[k]
    pad = wp.vec3(thickness)
    spread = step_upper[k] - step_lower[k]
    shift = 0.5 * (step_lower[k] + step_upper[k])
    meshes.translation[k] = wp.vec4(0.0)
    if wp.max(spread[0], wp.max(spread[1], spread[2])) <= 1.0e-3 * thickness:
        meshes.translation[k] = wp.vec4(shift[0], shift[1], shift[2], 1.0)
    meshes.motion[k] = wp.sqrt(meshes.motion[k])
    meshes.depth_reach[k] = wp.length(meshes.upper[k] - meshes.lower[k]) + 2.0 * thickness
    meshes.swept_lower[k] = meshes.swept_lower[k] - pad
    meshes.swept_upper[k] = meshes.swept_upper[k] + pad
    meshes.lower[k] = meshes.lower[k] - pad
    meshes.upper[k] = meshes.upper[k] + pad


@wp.kernel
def mesh_concavity(
    points_prev: wp.array(dtype=wp.vec3),
    points_curr: wp.array(dtype=wp.vec3),
    edge_quads: wp.array(dtype=wp.vec4i),
    meshes: MeshColliders,
    k: int,
):
    """Per edge of a closed mesh (face a, b, c and the far corner d of its neighbour): how far d
    rises above the plane of a, b, c, at every pose s = j / slots (points interpolated exactly as
    ``interpolate_points`` does); the maximum per pose goes to ``meshes.concavity[k * (slots + 1)
    + j]``.  A closed, connected mesh with no edge rising is convex."""
    e = wp.tid()
    quad = edge_quads[e]
    slots = meshes.slots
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
        wp.atomic_max(meshes.concavity, k * (slots + 1) + j, rise)


@wp.kernel
def capsule_transforms(packed: wp.array(dtype=float), capsules: CapsuleColliders, transforms: ColliderTransforms):
    """Capsule k's transforms from one upload (rows of 7 floats a, b, r: the previous pose of every
    capsule, then the current ones) and its bounds padded by the thickness.  The current transform's
    rotation is the previous one followed by the shortest turn of the axis, so interpolating the
    two turns the axis the short way; a turn about the axis itself changes nothing."""
    k = wp.tid()
    n = capsules.count
    row0 = 7 * k
    row1 = 7 * (n + k)
    pa0 = wp.vec3(packed[row0], packed[row0 + 1], packed[row0 + 2])
    pb0 = wp.vec3(packed[row0 + 3], packed[row0 + 4], packed[row0 + 5])
    pa1 = wp.vec3(packed[row1], packed[row1 + 1], packed[row1 + 2])
    pb1 = wp.vec3(packed[row1 + 3], packed[row1 + 4], packed[row1 + 5])
    z = wp.vec3(0.0, 0.0, 1.0)
    length0 = wp.length(pb0 - pa0)
    length1 = wp.length(pb1 - pa1)
    q0 = wp.quat_identity()
    if length0 > 0.0:
        q0 = rotation_between(z, (pb0 - pa0) / length0)
    q1 = q0
    if length1 > 0.0:
        if length0 > 0.0:
            q1 = wp.normalize(rotation_between((pb0 - pa0) / length0, (pb1 - pa1) / length1) * q0)
        else:
            q1 = rotation_between(z, (pb1 - pa1) / length1)
    center0 = 0.5 * (pa0 + pb0)
    center1 = 0.5 * (pa1 + pb1)
    transforms.capsule_transform0[k] = wp.transform(center0, q0)
    transforms.capsule_transform1[k] = wp.transform(center1, q1)
    transforms.capsule_shape[k] = wp.vec4(0.5 * length0, packed[row0 + 6], 0.5 * length1, packed[row1 + 6])
    # Over the frame the capsule stays within its largest extent of its center's straight path.
    thickness = capsules.thickness[k]
    reach = wp.vec3(0.5 * wp.max(length0, length1) + wp.max(packed[row0 + 6], packed[row1 + 6]) + thickness)
    capsules.swept_lower[k] = wp.min(center0, center1) - reach
    capsules.swept_upper[k] = wp.max(center0, center1) + reach
    pad1 = wp.vec3(packed[row1 + 6] + thickness)
    capsules.lower[k] = wp.min(pa1, pb1) - pad1
    capsules.upper[k] = wp.max(pa1, pb1) + pad1


@wp.kernel
def rigid_mesh_transforms(
    packed: wp.array(dtype=float),
    local_lower: wp.array(dtype=wp.vec3),
    local_upper: wp.array(dtype=wp.vec3),
    local_radius: wp.array(dtype=float),
    meshes: MeshColliders,
    transforms: ColliderTransforms,
):
    """Transforms and bounds of rigid mesh collider k from one upload (rows of 8 floats: position,
    rotation quaternion x y z w, scale; the previous pose of every mesh collider, then the current
    ones): its two poses (the current rotation on the short side of the previous one), no point
    motion in its local space, and bounds padded by the thickness (over the frame: its bounding
    sphere about its origin, ``local_radius``, along the straight path of the origin, which holds
    whatever the rotation)."""
    k = wp.tid()
    if transforms.mesh_rigid[k] == 0:
        return
    n = meshes.count
    row0 = 8 * k
    row1 = 8 * (n + k)
    q0 = wp.normalize(wp.quat(packed[row0 + 3], packed[row0 + 4], packed[row0 + 5], packed[row0 + 6]))
    q1 = wp.normalize(wp.quat(packed[row1 + 3], packed[row1 + 4], packed[row1 + 5], packed[row1 + 6]))
    if wp.dot(q0, q1) < 0.0:
        q1 = -q1
    p0 = wp.vec3(packed[row0], packed[row0 + 1], packed[row0 + 2])
    p1 = wp.vec3(packed[row1], packed[row1 + 1], packed[row1 + 2])
    scale0 = packed[row0 + 7]
    scale1 = packed[row1 + 7]
    transforms.mesh_transform0[k] = wp.transform(p0, q0)
    transforms.mesh_transform1[k] = wp.transform(p1, q1)
    transforms.mesh_scale[k] = wp.vec2(scale0, scale1)
    meshes.motion[k] = 0.0
    lo = local_lower[k]
    hi = local_upper[k]
    pad = meshes.thickness[k]
    meshes.depth_reach[k] = wp.length(hi - lo) * scale1 + 2.0 * pad
    radius = wp.vec3(wp.max(scale0, scale1) * local_radius[k] + pad)
    meshes.swept_lower[k] = wp.min(p0, p1) - radius
    meshes.swept_upper[k] = wp.max(p0, p1) + radius
    box_lo = wp.vec3(1.0e30)
    box_hi = wp.vec3(-1.0e30)
    pose = Pose()
    pose.position = p1
    pose.rotation = q1
    pose.scale = scale1
    for j in range(8):
        corner = wp.vec3(lo[0], lo[1], lo[2])
        if (j & 1) != 0:
            corner[0] = hi[0]
        if (j & 2) != 0:
            corner[1] = hi[1]
        if (j & 4) != 0:
            corner[2] = hi[2]
        w = to_world(pose, corner)
        box_lo = wp.min(box_lo, w)
        box_hi = wp.max(box_hi, w)
    meshes.lower[k] = box_lo - wp.vec3(pad)
    meshes.upper[k] = box_hi + wp.vec3(pad)


@wp.kernel
def history_reset(records: CollisionRecords):
    """Forget every vertex's collider history (a first frame: nothing is known yet); one thread per
    history row."""
    i = wp.tid()
    unknown = History()
    unknown.side = 0
    unknown.face = -1
    unknown.normal = wp.vec3(0.0)
    records.history[i] = unknown


@wp.kernel
def begin_frame_reset(records: CollisionRecords, candidate_count: wp.array(dtype=wp.int32)):
    """Clear the per-vertex results of the previous frame (one launch instead of four clears)."""
    i = wp.tid()
    records.flags[i] = 0
    records.penetration[i] = 0.0
    records.queries[i] = 0
    if i == 0:
        candidate_count[0] = 0
