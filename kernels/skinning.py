"""UsdSkel blend shapes, linear blend skinning and rigid point transforms.

Matrices follow Warp's column-vector convention (``p' = M p``).  USD's Gf matrices are row-vector
(``p' = [p, 1] M``), so the orchestration uploads their transposes.
"""

import warp as wp


@wp.kernel
def add_blend_shape_offsets(
    points: wp.array(dtype=wp.vec3),
    entry_starts: wp.array(dtype=wp.int32),
    entry_sub_shapes: wp.array(dtype=wp.int32),
    entry_offsets: wp.array(dtype=wp.vec3),
    sub_shape_weights: wp.array(dtype=wp.float32),
    shaped_points: wp.array(dtype=wp.vec3),
):
    """shaped_i = points_i + sum_e weight[sub_e] * offset_e over point i's entries
    [entry_starts[i], entry_starts[i + 1]): every (sub-shape, offset) pair of the blend shapes that
    move point i, in sub-shape order, as UsdSkel adds them."""
    i = wp.tid()
    p = points[i]
    for e in range(entry_starts[i], entry_starts[i + 1]):
        w = sub_shape_weights[entry_sub_shapes[e]]
        if w != 0.0:
            p = p + entry_offsets[e] * w
    shaped_points[i] = p


@wp.kernel
def skin_points_lbs(
    rest_points: wp.array(dtype=wp.vec3),
    joint_indices: wp.array2d(dtype=wp.int32),
    joint_weights: wp.array2d(dtype=wp.float32),
    joint_matrices: wp.array(dtype=wp.mat44),
    translation_shares: wp.array(dtype=wp.float32),
    skeleton_translation: wp.vec3,
    skinned_points: wp.array(dtype=wp.vec3),
):
    """skinned_i = sum_k w_ik * M[j_ik] * rest_i + share_i * t.

    Each M chains the geom-bind transform, the joint's skinning transform and the skeleton's
    local-to-world, whose translation ``t`` enters M as t / W (W: the mesh's typical weight sum);
    share_i = 1 - (sum_k w_ik) / W, computed in float64 at bind.  UsdSkel applies the skeleton's
    transform once, after the weighted sum, and does not renormalise the weights: the result is
    sum_k w_ik * (skeleton-space skinned point) + t for any weight sum.  Sharing t out by W keeps
    the float32 terms small where the weights sum to about W."""
    i = wp.tid()
    p = rest_points[i]
    acc = wp.vec3(0.0, 0.0, 0.0)
    for k in range(joint_indices.shape[1]):
        w = joint_weights[i, k]
        # Zero-weight slots (UsdSkel pads influences with them) add nothing.
        if w != 0.0:
            acc = acc + w * wp.transform_point(joint_matrices[joint_indices[i, k]], p)
    skinned_points[i] = acc + translation_shares[i] * skeleton_translation


@wp.kernel
def transform_points(
    points: wp.array(dtype=wp.vec3),
    matrix: wp.mat44,
    transformed: wp.array(dtype=wp.vec3),
):
    """transformed_i = matrix * points_i (an affine 4x4, e.g. a prim's local-to-world)."""
    i = wp.tid()
    transformed[i] = wp.transform_point(matrix, points[i])
