"""Pictures for the quality study: the same pose under several deformers, side by side, from one
camera, every face coloured by its edge strain (mean |len/len_rest - 1| of its edges) or by the
change of its bend angles (the largest at its edges, degrees)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from pyramid_warp.quality import QualityModel, _dihedral, _unit_normals, edge_strain  # noqa: E402

#: Strain that saturates the colour map.
STRAIN_RANGE = 0.3
#: Change of a bend angle (degrees) that saturates the colour map.
DIHEDRAL_RANGE = 60.0


def face_strain(model: QualityModel, points) -> np.ndarray:
    """Per-triangle mean strain of its three edges."""
    strain = edge_strain(model, points)
    lookup = {tuple(e): s for e, s in zip(model.edges.tolist(), strain)}
    tri = model.triangles
    values = np.zeros(len(tri))
    for c in range(3):
        a, b = tri[:, c], tri[:, (c + 1) % 3]
        values += [lookup.get((min(i, j), max(i, j)), 0.0) for i, j in zip(a.tolist(), b.tolist())]
    return values / 3.0


def face_dihedral_change(model: QualityModel, points) -> np.ndarray:
    """Per-triangle largest change of the bend angle at its interior edges, degrees."""
    x = _welded(model, points)
    change = np.degrees(np.abs(np.angle(np.exp(1j * (_dihedral(model, x, _unit_normals(x, model.triangles))
                                                     - model.rest_dihedral)))))
    values = np.zeros(len(model.triangles))
    for side in (0, 1):
        np.maximum.at(values, model.hinge_faces[:, side], change)
    return values


#: What a face's colour shows: (per-face values, saturating value, colour bar label).
COLOURINGS = {
    "strain": (face_strain, STRAIN_RANGE, "edge strain |l/l0 - 1|"),
    "dihedral": (face_dihedral_change, DIHEDRAL_RANGE, "largest bend-angle change at the face's edges (deg)"),
}


def _welded(model: QualityModel, points) -> np.ndarray:
    points = np.asarray(points, np.float64)
    return model.welding.collapse(points) if len(points) == model.num_points and not model.welding.is_identity else points


def draw_panels(path, model: QualityModel, poses: dict, title: str, view=(15.0, -60.0), up: int = 1,
                colouring: str = "strain") -> None:
    """One panel per entry of ``poses`` (label -> points), same camera and bounds, faces coloured by
    ``colouring`` (a key of :data:`COLOURINGS`)."""
    face_values, value_range, label_text = COLOURINGS[colouring]
    labels = list(poses)
    welded = {k: _welded(model, v) for k, v in poses.items()}
    # One scale for every panel (the largest pose), each panel centred on its own pose.
    half = max(np.ptp(p, axis=0).max() for p in welded.values()) / 2
    fig = plt.figure(figsize=(2.9 * len(labels), 4.6), dpi=110)
    cmap = plt.get_cmap("inferno_r")
    # Show the stage's up axis as the plot's z.
    order = [a for a in (0, 1, 2) if a != up]
    axes_order = [order[0], order[1], up]
    for n, label in enumerate(labels):
        ax = fig.add_subplot(1, len(labels), n + 1, projection="3d")
        pts = welded[label][:, axes_order]
        colours = cmap(np.clip(face_values(model, welded[label]) / value_range, 0.0, 1.0))
        poly = Poly3DCollection(pts[model.triangles], facecolors=colours, edgecolors=(0, 0, 0, 0.15), linewidths=0.2)
        ax.add_collection3d(poly)
        c = ((welded[label].min(0) + welded[label].max(0)) / 2)[axes_order]
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_zlim(c[2] - half, c[2] + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.35)
        ax.view_init(elev=view[0], azim=view[1])
        ax.set_axis_off()
        ax.set_title(label, fontsize=9)
    fig.subplots_adjust(left=0.0, right=0.9, bottom=0.0, top=0.92, wspace=0.0)
    fig.suptitle(title, fontsize=10)
    mappable = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, value_range))
    fig.colorbar(mappable, ax=fig.axes, shrink=0.6, label=label_text, pad=0.01)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
