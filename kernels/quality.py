"""Skin-quality kernels (``pyramid_warp.quality``): the per-triangle fold test, one thread per
triangle, gather only, float64.

A triangle is folded when it is turned inside out relative to the rotation that best maps its rest
neighbourhood onto the deformed one: the Kabsch fit ``R = V diag(1, 1, det) U^T`` of the patch
covariance ``H = sum (r_u - c_r)(x_u - c_x)^T = U S V^T``, reflections excluded.
"""

import warp as wp


@wp.kernel
def fold_test(
    patch_offsets: wp.array(dtype=wp.int32),
    patch_vertices: wp.array(dtype=wp.int32),
    triangles: wp.array(dtype=wp.vec3i),
    rest: wp.array(dtype=wp.vec3d),
    rest_normals: wp.array(dtype=wp.vec3d),
    points: wp.array(dtype=wp.vec3d),
    folded: wp.array(dtype=wp.uint8),
):
    f = wp.tid()
    begin = patch_offsets[f]
    end = patch_offsets[f + 1]
    count = wp.float64(end - begin)
    c_rest = wp.vec3d()
    c_now = wp.vec3d()
    for s in range(begin, end):
        u = patch_vertices[s]
        c_rest += rest[u]
        c_now += points[u]
    c_rest = c_rest / count
    c_now = c_now / count
    h = wp.mat33d()
    for s in range(begin, end):
        u = patch_vertices[s]
        h += wp.outer(rest[u] - c_rest, points[u] - c_now)
    u_mat = wp.mat33d()
    sigma = wp.vec3d()
    v_mat = wp.mat33d()
    wp.svd3(h, u_mat, sigma, v_mat)
    d = wp.float64(1.0)
    if wp.determinant(v_mat * wp.transpose(u_mat)) < wp.float64(0.0):
        d = wp.float64(-1.0)
    rotation = v_mat * wp.diag(wp.vec3d(wp.float64(1.0), wp.float64(1.0), d)) * wp.transpose(u_mat)
    tri = triangles[f]
    a = points[tri[0]]
    normal = wp.cross(points[tri[1]] - a, points[tri[2]] - a)
    folded[f] = wp.uint8(0)
    if wp.dot(rotation * rest_normals[f], normal) < wp.float64(0.0):
        folded[f] = wp.uint8(1)
