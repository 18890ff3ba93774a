"""Pictures for the quality study: the same pose under several deformers, side by side, from one
camera, every face coloured by its edge strain (mean |len/len_rest - 1| of its edges)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from pyramid_warp.quality import QualityModel, edge_strain  # noqa: E402

#: Strain that saturates the colour map.
STRAIN_RANGE = 0.3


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


def _welded(model: QualityModel, points) -> np.ndarray:
    points = np.asarray(points, np.float64)
    return model.welding.collapse(points) if len(points) == model.num_points and not model.welding.is_identity else points


def draw_panels(path, model: QualityModel, poses: dict, title: str, view=(15.0, -60.0), up: int = 1) -> None:
    """One panel per entry of ``poses`` (label -> points), same camera and bounds."""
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
        colours = cmap(np.clip(face_strain(model, welded[label]) / STRAIN_RANGE, 0.0, 1.0))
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
    mappable = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, STRAIN_RANGE))
    fig.colorbar(mappable, ax=fig.axes, shrink=0.6, label="edge strain |l/l0 - 1|", pad=0.01)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
