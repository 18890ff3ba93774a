"""Delta Mush (Mancewicz, Derksen, Rijpkema, Wilson, DigiPro 2014), the baseline the quality study
compares against: NumPy, float64, on the welded mesh.

Bind: smooth the rest mesh ``iterations`` times (uniform one-ring Laplacian, step ``step``) and store
each vertex's delta (rest minus smoothed rest) in frames of the smoothed rest mesh: its area-weighted
vertex normal with the tangent toward each ring neighbour, one frame per neighbour (the averaged
form common in production implementations; a single-neighbour frame swings on coarse meshes).
Deform: smooth the input the same way, rebuild the frames on it and add the mean of the deltas
carried by each frame.  Smoothing commutes with
rigid motion and the frames turn with it, so rest and rigid motions are reproduced exactly.
"""

from __future__ import annotations

import numpy as np

from pyramid_warp.core.topology import build_topology, triangulate, weld_vertices


class DeltaMush:
    """Delta Mush bound to one rest mesh; ``deform(points)`` returns the deformed points in the mesh's
    own vertex order."""

    def __init__(self, rest_points, face_vertex_counts, face_vertex_indices, iterations: int = 10,
                 step: float = 0.5, weld_tolerance: float = 1e-7):
        rest_points = np.asarray(rest_points, dtype=np.float64)
        diagonal = float(np.linalg.norm(np.ptp(rest_points, axis=0)))
        self.welding = weld_vertices(rest_points, face_vertex_counts, face_vertex_indices, weld_tolerance * diagonal)
        rest = self.welding.collapse(rest_points)
        topology = build_topology(len(rest), self.welding.face_vertex_counts, self.welding.face_vertex_indices,
                                  non_manifold="freeze")
        self.iterations, self.step = int(iterations), float(step)
        self.owner = np.repeat(np.arange(topology.num_points), topology.valence)
        self.neighbors = topology.ring_neighbors.astype(np.int64)
        self.valence = np.maximum(topology.valence, 1).astype(np.float64)
        self.triangles = triangulate(self.welding.face_vertex_counts, self.welding.face_vertex_indices).reshape(-1, 3)
        smoothed = self.smooth(rest)
        frames = self.frames(smoothed)
        self.deltas = np.einsum("sij,sj->si", frames, (rest - smoothed)[self.owner])  # per ring slot, frame coordinates

    def smooth(self, points: np.ndarray) -> np.ndarray:
        """``iterations`` sweeps of x <- x + step (mean of ring - x)."""
        x = points.copy()
        for _ in range(self.iterations):
            mean = np.stack([np.bincount(self.owner, weights=x[self.neighbors, c], minlength=len(x)) for c in range(3)], 1)
            mean /= self.valence[:, None]
            has_ring = self.valence[:, None] > 0
            x = np.where(has_ring, x + self.step * (mean - x), x)
        return x

    def frames(self, points: np.ndarray) -> np.ndarray:
        """(E, 3, 3) orthonormal frames per ring slot, rows (tangent toward the neighbour, bitangent,
        the vertex normal)."""
        a, b, c = (points[self.triangles[:, k]] for k in range(3))
        face = np.cross(b - a, c - a)
        normal = np.zeros_like(points)
        for k in range(3):
            np.add.at(normal, self.triangles[:, k], face)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        normal = normal[self.owner]
        toward = points[self.neighbors] - points[self.owner]
        tangent = toward - np.einsum("ij,ij->i", toward, normal)[:, None] * normal
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-300)
        return np.stack([tangent, np.cross(normal, tangent), normal], axis=1)

    def deform(self, points) -> np.ndarray:
        x = self.welding.collapse(np.asarray(points, dtype=np.float64))
        smoothed = self.smooth(x)
        carried = np.einsum("sij,si->sj", self.frames(smoothed), self.deltas)
        mean = np.stack([np.bincount(self.owner, weights=carried[:, c], minlength=len(x)) for c in range(3)], 1)
        out = smoothed + mean / self.valence[:, None]
        return self.welding.expand(out)
