"""The generated tube's two ways of closing its ends (``scenes.TUBE_CAPS``): a fan's centre sees the
whole ring, a graded cap's rings keep every vertex at most seven neighbours; both close the tube
into an outward-wound 2-manifold that the deformer reproduces at rest."""

import numpy as np
import pytest

import pyramid_warp as pw
from pyramid_warp import scenes
from pyramid_warp.core.model import enclosed_volume
from pyramid_warp.core.topology import build_topology


def prism_volume(segments: int, length: float, radius: float) -> float:
    """The volume of the tube's polygonal prism (a ring of ``segments`` is a regular polygon)."""
    return 0.5 * segments * np.sin(2.0 * np.pi / segments) * radius * radius * length


def edge_face_counts(counts, indices) -> np.ndarray:
    """How many faces share each undirected edge of the polygon mesh."""
    faces = np.split(np.asarray(indices), np.cumsum(counts)[:-1])
    edges = np.concatenate([np.stack([f, np.roll(f, -1)], axis=1) for f in faces])
    _, shared = np.unique(np.sort(edges, axis=1), axis=0, return_counts=True)
    return shared


@pytest.mark.parametrize("cap", scenes.TUBE_CAPS)
@pytest.mark.parametrize("segments", [3, 7, 12, 40, 97])
def test_a_capped_tube_is_closed_outward_and_its_valence_follows_the_cap(cap, segments):
    rest, counts, indices = scenes.tube_mesh(6, segments, 10.0, 2.0, cap=cap)
    assert np.all(edge_face_counts(counts, indices) == 2)  # closed: every edge between two faces
    valence = np.diff(build_topology(len(rest), counts, indices).ring_offsets)  # refuses a non-manifold mesh
    if cap == "fan":
        assert valence.max() == max(segments, 4)
    else:
        assert valence.max() <= 7
    # Outward winding: the enclosed volume is the prism's, to round-off.
    topology = build_topology(len(rest), counts, indices)
    assert enclosed_volume(topology, rest, device="cpu") == pytest.approx(prism_volume(segments, 10.0, 2.0), rel=1e-12)
    assert len(rest) == 6 * segments + 2 * scenes.cap_points(segments, cap)
    caps = rest[6 * segments:]  # in the end planes, inside the rim
    assert set(np.round(caps[:, 0], 12)) <= {0.0, 10.0}
    assert np.all(np.hypot(caps[:, 1], caps[:, 2]) <= 2.0 + 1e-12)


def test_graded_caps_have_near_equilateral_triangles():
    rest, counts, indices = scenes.tube_mesh(4, 289, 30.0, 4.0, cap="graded")
    faces = np.split(indices, np.cumsum(counts)[:-1])
    triangles = np.array([f for f in faces if len(f) == 3])
    a, b, c = rest[triangles[:, 0]], rest[triangles[:, 1]], rest[triangles[:, 2]]
    edges = np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)], axis=1)
    assert np.max(edges.max(axis=1) / edges.min(axis=1)) < 2.0
    rim_edge = 2.0 * 4.0 * np.sin(np.pi / 289)
    assert np.median(edges) == pytest.approx(rim_edge, rel=0.25)


def test_the_deformer_reproduces_a_graded_tube_at_rest():
    rest, counts, indices = scenes.tube_mesh(8, 24, 10.0, 2.0, cap="graded")
    deformer = pw.Deformer(rest, counts, indices)
    out = deformer.solve(rest)
    diagonal = np.linalg.norm(rest.max(axis=0) - rest.min(axis=0))
    assert np.abs(out - rest).max() <= 1e-6 * diagonal


def test_an_unknown_cap_is_refused_by_name():
    with pytest.raises(ValueError, match="cap 'dome'"):
        scenes.tube_mesh(4, 8, 1.0, 1.0, cap="dome")
