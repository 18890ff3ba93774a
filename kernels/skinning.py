"""Linear blend skinning and rigid point transforms.

Matrices follow Warp's column-vector convention (``p' = M p``).  USD's Gf matrices are row-vector
(``p' = [p, 1] M``), so the orchestration uploads their transposes.
"""

import warp as wp


@wp.kernel
def skin_points_lbs(
    rest_points: wp.array(dtype=wp.vec3),
    joint_indices: wp.array2d(dtype=wp.int32),
    joint_weights: wp.array2d(dtype=wp.float32),
    joint_matrices: wp.array(dtype=wp.mat44),
    skinned_points: wp.array(dtype=wp.vec3),
):
    """skinned_i = sum_k w_ik * M[j_ik] * rest_i, where each M already chains the geom-bind
    transform, the joint's skinning transform and the skeleton's local-to-world."""
    i = wp.tid()
    p = rest_points[i]
    acc = wp.vec3(0.0, 0.0, 0.0)
    for k in range(joint_indices.shape[1]):
        w = joint_weights[i, k]
        # Zero-weight slots may hold any joint index (UsdSkel pads influences with index 0).
        if w != 0.0:
            acc = acc + w * wp.transform_point(joint_matrices[joint_indices[i, k]], p)
    skinned_points[i] = acc


@wp.kernel
def transform_points(
    points: wp.array(dtype=wp.vec3),
    matrix: wp.mat44,
    transformed: wp.array(dtype=wp.vec3),
):
    """transformed_i = matrix * points_i (an affine 4x4, e.g. a prim's local-to-world)."""
    i = wp.tid()
    transformed[i] = wp.transform_point(matrix, points[i])
