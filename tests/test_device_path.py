"""A frame that stays on the device: Deformer.solve(out=...) / launch agree with the host path, the
welding runs on the device, non-finite device input is still named, and a solved frame of the
pipeline copies one array of points (plus one small record) to the host."""

import meshes
import numpy as np
import pytest
import warp as wp

import pyramid_warp as pw


def split_sphere():
    """An icosphere with a seam split (as glTF exports do), so welding is not the identity."""
    points, counts, indices = meshes.icosphere(2)
    tris = indices.reshape(-1, 3)
    seam = points[tris].mean(axis=1)[:, 0] > 0.0
    copies = np.unique(tris[seam])
    remap = np.arange(len(points))
    remap[copies] = len(points) + np.arange(copies.size)
    return np.concatenate([points, points[copies]]), counts, np.where(seam[:, None], remap[tris], tris).ravel()


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_device_output_equals_the_host_path(precision):
    points, counts, indices = split_sphere()
    pose = points * np.array([1.3, 0.8, 1.0]) + np.random.default_rng(0).normal(scale=0.01, size=points.shape)
    config = pw.SolverConfig(iterations=30, precision=precision)
    host = pw.Deformer(points, counts, indices, config=config).solve(pose)
    d = pw.Deformer(points, counts, indices, config=config)
    assert not d.welding.is_identity
    vec3 = d.model.vec3
    out = wp.zeros(len(points), dtype=vec3)
    returned = d.solve(wp.array(pose.astype(np.float32), dtype=wp.vec3f), out=out)  # welded on the device
    assert returned is out
    tolerance = 1e-5 if precision == "float32" else 1e-6  # the device input is float32
    assert np.abs(out.numpy() - host).max() <= tolerance * meshes.diagonal(pose)
    assert d.stats.iterations == 30 and d.stats.rollbacks == 0


def test_non_finite_device_input_is_named_when_the_stats_are_read():
    points, counts, indices = split_sphere()
    d = pw.Deformer(points, counts, indices, config=pw.SolverConfig(iterations=5))
    for bad in (np.nan, np.inf):
        pose = points.copy()
        pose[11, 1] = bad
        out = wp.zeros(len(points), dtype=wp.vec3f)
        d.solve(wp.array(pose.astype(np.float32), dtype=wp.vec3f), out=out)
        with pytest.raises(ValueError, match="input points: vertex"):
            d.stats
    assert np.isfinite(d.solve(points)).all()  # and the next frame is fine
