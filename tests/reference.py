"""An independent float64 implementation of the bind and one iteration, written per vertex in plain
numpy with loops (it calls neither the kernels nor pyramid_warp.bind), to check both against."""

import math

import numpy as np


def ring_of(topology, v):
    return topology.ring_neighbors[topology.ring_offsets[v]:topology.ring_offsets[v + 1]].astype(int)


def ring_frame(points, ring, v):
    """Normal, centroid of the ring (StretchMesh's cyclic cross-product normal)."""
    u = points[ring]
    m = np.zeros(3)
    for j in range(len(ring)):
        m += np.cross(u[j], u[(j + 1) % len(ring)])
    c = u.mean(axis=0)
    return m / np.linalg.norm(m), c


def bind_vertex(points, ring, v):
    """Mean-value weights (cyclic slot order), slopes and height of vertex v at rest."""
    n, c = ring_frame(points, ring, v)
    h = [(points[q] - c) @ n for q in ring]
    b = (points[v] - c) @ n
    yv = points[v] - b * n
    proj = [points[q] - h[j] * n for j, q in enumerate(ring)]
    e1 = proj[0] - yv
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    angles, radii = [], []
    for j, p in enumerate(proj):
        d = p - yv
        radii.append(math.hypot(d @ e1, d @ e2))
        a = 0.0 if j == 0 else math.atan2(d @ e2, d @ e1) % (2 * math.pi)
        angles.append(a)
    order = sorted(range(len(ring)), key=lambda j: angles[j])
    k = len(ring)
    raw = {}
    for pos, j in enumerate(order):
        before = angles[j] - angles[order[pos - 1]] if pos > 0 else angles[j] + 2 * math.pi - angles[order[-1]]
        nxt = order[(pos + 1) % k]
        after = angles[nxt] - angles[j] if pos < k - 1 else angles[order[0]] + 2 * math.pi - angles[j]
        raw[j] = (math.tan(before / 2) + math.tan(after / 2)) / radii[j]
    total = sum(raw.values())
    weights = np.array([raw[j] / total for j in range(k)])
    slopes = np.array([(b - h[j]) / radii[j] for j in range(k)])
    return weights, slopes, b


def pyramid_position(points, ring, v, weights, slopes, b, height_mode):
    n, c = ring_frame(points, ring, v)
    y = np.zeros(3)
    proj, hs = [], []
    for j, q in enumerate(ring):
        h = (points[q] - c) @ n
        p = points[q] - h * n
        proj.append(p)
        hs.append(h)
        y += weights[j] * p
    if height_mode == "absolute":
        height = b
    else:
        height = sum(weights[j] * (np.linalg.norm(y - proj[j]) * slopes[j] + hs[j]) for j in range(len(ring)))
    return y + height * n


def one_iteration(topology, coords, x, target, attract, height_mode, stiffness=0.0, edge_weight=0.0,
                  edge_rest=None, strain=(0.9, 1.1), locked=None):
    """One local/global step (Jacobi; no Chebyshev) from iterate x, weights as in the energy:
    ``attract`` and ``stiffness`` one per vertex or one for all, ``edge_weight`` one per ring entry
    or one for all; ``locked`` vertices (and degenerate ones) take the target."""
    n = topology.num_points
    attract = np.broadcast_to(np.asarray(attract, dtype=np.float64), (n,))
    stiffness = np.broadcast_to(np.asarray(stiffness, dtype=np.float64), (n,))
    edge_weight = np.broadcast_to(np.asarray(edge_weight, dtype=np.float64), (len(topology.ring_neighbors),))
    locked = np.zeros(n, dtype=bool) if locked is None else np.asarray(locked, dtype=bool)
    out = x.copy()
    for v in range(n):
        ring = ring_of(topology, v)
        if coords.degeneracy[v] or locked[v]:
            out[v] = target[v]
            continue
        lo, hi = topology.ring_offsets[v], topology.ring_offsets[v + 1]
        z = pyramid_position(x, ring, v, coords.weights[lo:hi], coords.slopes[lo:hi], coords.heights[v], height_mode)
        num = z + attract[v] * target[v]
        den = 1.0 + attract[v]
        for j, q in enumerate(ring):
            w = edge_weight[lo + j]
            if w > 0:
                e = x[v] - x[q]
                length = np.linalg.norm(e)
                rest = edge_rest[lo + j]
                allowed = min(max(length, strain[0] * rest), strain[1] * rest)
                num += w * (x[q] + e * allowed / length)
                den += w
        x_hat = num / den
        out[v] = x[v] + (1.0 - stiffness[v]) * (x_hat - x[v])
    return out


def dynamics_measures(mass, attraction, inertia_weight, locked, position, velocity, frame_input, input_start,
                      output, inertia_target, frame_time):
    """The report's dynamics figures of one frame in float64 on the host, from the state and the
    per-vertex parameters (what ``DynamicsStepper.frame_measures`` reduces on the device, without
    the shape energy): kinetic, relative-kinetic and attraction energies, the free vertices'
    inertia/damping energy, the largest lag and input motion, the input's bounding-box diagonal."""
    x, v, t, t0 = (np.asarray(a, dtype=np.float64) for a in (position, velocity, frame_input, input_start))
    relative = v - (t - t0) / frame_time
    free = ~np.asarray(locked, dtype=bool)
    s = np.asarray(inertia_target, dtype=np.float64)
    return {
        "kinetic": 0.5 * float(np.sum(mass * np.einsum("ij,ij->i", v, v))),
        "relative": 0.5 * float(np.sum(mass * np.einsum("ij,ij->i", relative, relative))),
        "attraction": 0.5 * float(np.sum(attraction * np.einsum("ij,ij->i", x - t, x - t))),
        "inertia": 0.5 * float(np.sum((inertia_weight * np.einsum("ij,ij->i", x - s, x - s))[free])),
        "lag": float(np.linalg.norm(np.asarray(output, dtype=np.float64) - t, axis=1).max()),
        "motion": float(np.linalg.norm(t - t0, axis=1).max()),
        "diagonal": float(np.linalg.norm(np.ptp(t, axis=0))),
    }


def hinge_angle(a, b, c, d):
    """Bend angle of hinge (a, b) between triangles (a, b, c) and (b, a, d), 0 when flat."""
    e = b - a
    n1 = np.cross(e, c - a)
    n2 = np.cross(d - a, e)
    n1 /= np.linalg.norm(n1)
    n2 /= np.linalg.norm(n2)
    return math.atan2(np.cross(n2, n1) @ (e / np.linalg.norm(e)), n1 @ n2)


def _wrap(angle):
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def hinge_points(points, corners):
    """A hinge's four points (``core/hinges.py``): edge a, b, then the wings c and d."""
    p = np.asarray(points, dtype=np.float64)[corners]
    return p[0], p[1], p[2], p[3]


def hinge_moves(x, target, hinge_vertices, rest_angle, step=1e-6):
    """Per hinge, {vertex: move} of the bending projection: the least displacement of the hinge's
    vertices (to first order) that brings the angle into [rest + min(d, 0), rest + max(d, 0)], d the
    target's change; the angle's gradient by central differences over each vertex."""
    moves = []
    for h, corners in enumerate(hinge_vertices):
        vertices = sorted(set(int(v) for v in corners))
        change = _wrap(hinge_angle(*hinge_points(x, corners)) - rest_angle[h])
        d = _wrap(hinge_angle(*hinge_points(target, corners)) - rest_angle[h])
        goal = min(max(change, min(d, 0.0)), max(d, 0.0))
        if goal == change:
            moves.append({})
            continue
        scale = step * np.linalg.norm(x[corners[1]] - x[corners[0]])
        grad = np.zeros((len(vertices), 3))
        for m, v in enumerate(vertices):
            for k in range(3):
                up, down = x.copy(), x.copy()
                up[v, k] += scale
                down[v, k] -= scale
                grad[m, k] = _wrap(hinge_angle(*hinge_points(up, corners)) - hinge_angle(*hinge_points(down, corners))) / (2.0 * scale)
        moves.append(dict(zip(vertices, grad * (goal - change) / np.sum(grad * grad))))
    return moves


def one_bending_iteration(x, target, attract, hinge_vertices, rest_angle, hinge_weight):
    """One Jacobi step of the attraction and bending terms alone: each vertex the weighted mean of
    its input and of its hinges' projections."""
    x = np.asarray(x, dtype=np.float64)
    moves = hinge_moves(x, target, hinge_vertices, rest_angle)
    num = attract * target
    den = np.full(len(x), attract)
    for h, corners in enumerate(hinge_vertices):
        for v in set(int(v) for v in corners):
            num[v] += hinge_weight[h] * (x[v] + moves[h].get(v, 0.0))
            den[v] += hinge_weight[h]
    return num / den[:, None]


def enclosed_volume(topology, points):
    """(1/6) sum of w x_a . (x_b x x_c) over ``topology.triangles`` and their weights, in NumPy about
    the points' mean (``core.model.enclosed_volume`` computes the determinants on a device)."""
    x = np.asarray(points, dtype=np.float64)
    x = x - x.mean(axis=0)
    a, b, c = (x[topology.triangles[:, m]] for m in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)) @ topology.triangle_weights / 6.0)
