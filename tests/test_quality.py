"""Skin quality: the metrics on deformations with a known answer, the Delta Mush baseline's
exactness, and the four usd-wg characters at the default settings against linear blend skinning."""

import sys
from pathlib import Path

import meshes
import numpy as np
import pytest

import pyramid_warp as pw
from pyramid_warp.quality import bind_quality, fold_mask, frame_quality, summarize_frames

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import characters  # noqa: E402
from delta_mush import DeltaMush  # noqa: E402


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def quad_tube(radius=1.0, length=6.0, around=24, along=40):
    """An open tube of quads along x (only axial and circumferential edges)."""
    x = np.linspace(0.0, length, along + 1)
    phi = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    gx, gp = np.meshgrid(x, phi, indexing="ij")
    points = np.stack([gx, radius * np.cos(gp), radius * np.sin(gp)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(along), np.arange(around), indexing="ij")
    a = i * around + j
    b = i * around + (j + 1) % around
    quads = np.stack([a, b, b + around, a + around], -1).reshape(-1, 4)
    return points, np.full(len(quads), 4), quads.ravel(), gx.ravel(), gp.ravel()


# ------------------------------------------------------------------------------------------------
# Metrics with known answers


def test_uniformly_scaled_sphere():
    rest, counts, indices = meshes.icosphere(3)
    q = bind_quality(rest, counts, indices)
    scaled = 1.1 * rest
    row = frame_quality(q, scaled, input_points=rest)
    assert q.closed
    assert row["strain_rms"] == pytest.approx(0.1, abs=1e-12)
    assert row["strain_p99"] == pytest.approx(0.1, abs=1e-12)
    assert row["dihedral_rms_deg"] == pytest.approx(0.0, abs=1e-9)
    assert row["volume_change"] == pytest.approx(1.1 ** 3 - 1.0, abs=1e-12)
    assert row["folds"] == 0 and row["new_folds"] == 0 and row["flipped_faces"] == 0
    radius = np.linalg.norm(rest, axis=1)
    assert row["distance_max"] == pytest.approx(0.1 * radius.max() / q.diagonal, rel=1e-12)
    assert row["distance_rms"] == pytest.approx(0.1 * np.sqrt(np.mean(radius ** 2)) / q.diagonal, rel=1e-12)


def test_rigid_motion_changes_nothing_and_a_slid_vertex_folds():
    rest, counts, indices = meshes.icosphere(3)
    q = bind_quality(rest, counts, indices)
    moved = rest @ rotation([1, 2, 3], 0.9).T + [4.0, -2.0, 1.0]
    row = frame_quality(q, moved, input_points=moved)
    assert row["strain_rms"] < 1e-14 and row["dihedral_rms_deg"] < 1e-9 and abs(row["volume_change"]) < 1e-14
    assert row["folds"] == 0
    # A vertex slid over a ring neighbour folds the two faces on their shared edge over.
    ring = sorted({int(v) for tri in q.triangles if 0 in tri for v in tri} - {0})
    folded_pose = rest.copy()
    folded_pose[0] = rest[0] + 1.5 * (rest[ring[0]] - rest[0])
    folded = frame_quality(q, folded_pose, input_points=rest)
    assert folded["folds"] == folded["new_folds"] == folded["flipped_faces"] == 2
    assert frame_quality(q, folded_pose, input_points=folded_pose)["new_folds"] == 0


@pytest.mark.cuda
def test_the_fold_test_runs_on_cuda():
    # A CUDA run's --report measures folds on its own device (the GPU machine may have no CPU compiler).
    rest, counts, indices = meshes.icosphere(3)
    q = bind_quality(rest, counts, indices, device="cuda:0")
    ring = sorted({int(v) for tri in q.triangles if 0 in tri for v in tri} - {0})
    folded_pose = rest.copy()
    folded_pose[0] = rest[0] + 1.5 * (rest[ring[0]] - rest[0])
    folds = fold_mask(q, folded_pose)
    sharing = [f for f, tri in enumerate(q.triangles) if 0 in tri and ring[0] in tri]
    assert sorted(np.flatnonzero(folds).tolist()) == sorted(sharing) and len(sharing) == 2
    assert not fold_mask(q, rest @ rotation([1, 2, 3], 0.9).T).any()


def test_bent_tube_has_the_closed_form_strain():
    """A tube bent into an arc of centre-line radius R: a fibre at height y = r cos(phi) toward the
    centre lies on radius R - y, so an axial edge of rest length dx becomes the chord
    2 (R - y) sin(dx / 2R); circumferential edges keep their length."""
    r, length, big_r = 1.0, 6.0, 4.0
    points, counts, indices, x, phi = quad_tube(r, length)
    q = bind_quality(points, counts, indices)
    y = r * np.cos(phi)
    theta, rho = x / big_r, big_r - y
    bent = np.stack([rho * np.sin(theta), big_r - rho * np.cos(theta), r * np.sin(phi)], -1)
    row = frame_quality(q, bent, input_points=bent)

    dx = length / 40
    around = 24
    axial_y = r * np.cos(np.linspace(0.0, 2 * np.pi, around, endpoint=False))
    axial = np.abs(2.0 * (big_r - axial_y) * np.sin(dx / (2.0 * big_r)) / dx - 1.0)
    expected = np.concatenate([np.tile(axial, 40), np.zeros(around * 41)])
    assert not q.closed and row.get("volume_change") is None
    assert row["strain_rms"] == pytest.approx(np.sqrt(np.mean(expected ** 2)), rel=1e-10)
    assert row["strain_p99"] == pytest.approx(np.percentile(expected, 99), rel=1e-10)
    assert row["folds"] == 0 and row["flipped_faces"] == 0


# ------------------------------------------------------------------------------------------------
# Delta Mush baseline


@pytest.mark.parametrize("iterations", [1, 10, 40])
def test_delta_mush_reproduces_rest_and_rigid_motion(iterations):
    for rest, counts, indices in (meshes.icosphere(3), meshes.bumpy_grid(9)):
        diag = meshes.diagonal(rest)
        mush = DeltaMush(rest, counts, indices, iterations=iterations)
        assert np.abs(mush.deform(rest) - rest).max() <= 1e-10 * diag
        moved = rest @ rotation([0.3, -1, 0.5], 2.1).T + [10.0, 3.0, -7.0]
        assert np.abs(mush.deform(moved) - moved).max() <= 1e-10 * diag


def test_delta_mush_smooths_a_stretched_patch_more_with_more_iterations():
    rest, counts, indices = meshes.icosphere(3)
    q = bind_quality(rest, counts, indices)
    noisy = rest + np.random.default_rng(1).normal(0.0, 0.02, rest.shape)
    strains = [frame_quality(q, DeltaMush(rest, counts, indices, iterations=k).deform(noisy))["strain_rms"]
               for k in (0, 2, 10)]
    assert strains[0] > strains[1] > strains[2]


# ------------------------------------------------------------------------------------------------
# The characters at the default settings

#: New folds the defaults may add on a character (faces inside out relative to their
#: neighbourhood's rotation that LBS did not have), worst frame; measured 9, 3, 0, 0 (12, 5, 0, 0
#: before the bending term).
ALLOWED_NEW_FOLDS = {"CesiumMan": 12, "Elephant": 5, "RiggedFigure": 0, "RiggedSimple": 1}
#: LBS strain RMS above which the defaults must halve it (else stay within 10% of it).
STRAINED = 0.05


def character_rows(name):
    assets = characters.ASSETS
    if not characters.asset_path(name, assets).is_file():
        pytest.skip(f"{characters.asset_path(name, assets)} is not available (set PYRAMID_WARP_ASSETS)")
    mesh = characters.load_character(name)[0]  # the skin (the Elephant's monochord string is rigid)
    q = bind_quality(mesh.rest, mesh.counts, mesh.indices)
    deformer = pw.Deformer(mesh.rest, mesh.counts, mesh.indices)
    lbs, ours, residuals, rollbacks = [], [], [], []
    for frame in mesh.frames:
        lbs.append(frame_quality(q, frame))
        ours.append(frame_quality(q, deformer.solve(frame), input_points=frame))
        residuals.append(deformer.stats.final_residual)
        rollbacks.append(deformer.stats.rollbacks)
    return deformer, summarize_frames(lbs), summarize_frames(ours), np.array(residuals), np.array(rollbacks)


@pytest.mark.parametrize("name", list(characters.CHARACTERS))
def test_defaults_beat_lbs_and_settle_on_the_characters(name):
    deformer, lbs, ours, residuals, rollbacks = character_rows(name)
    # Settles on every frame, no rollback.
    assert residuals.max() <= 1e-3 and rollbacks.sum() == 0
    if name == "CesiumMan":
        assert np.median(residuals) <= 1.5e-5  # measured 1.1e-5 (4.6e-6 with the pyramid and attraction only)
    # Strain: halved where LBS strains the skin, within 10% of it elsewhere.
    limit = 0.5 if lbs["strain_rms"] > STRAINED else 1.1
    assert ours["strain_rms"] <= limit * lbs["strain_rms"]
    assert ours["strain_p99"] <= 1.1 * lbs["strain_p99"]
    # Volume within 1% of rest, or closer to rest than LBS.
    assert abs(ours["volume_change"]) <= max(0.01, abs(lbs["volume_change"]))
    assert ours["new_folds"] <= ALLOWED_NEW_FOLDS[name]
    assert ours["folds"] <= lbs["folds"] + ALLOWED_NEW_FOLDS[name]
    # Bend angles no further from rest than LBS's (RiggedFigure's thin shoulder strips creased to
    # 2.1x LBS's change before the bending term; measured 0.91, 0.98, 0.87, 0.97 x LBS now).
    assert ours["dihedral_rms_deg"] <= 1.1 * lbs["dihedral_rms_deg"]
    # The coarse tube takes scale-safe heights at bind; the others keep absolute ones.
    assert deformer.height_mode == ("scale_safe" if name == "RiggedSimple" else "absolute")


# ------------------------------------------------------------------------------------------------
# height_mode = "auto"


def hinge_bend(points, angle):
    """The tube's far half turned by ``angle`` about z at x = 4.5, blended over x in [3.6, 5.4]."""
    w = np.clip((points[:, 0] - 3.6) / 1.8, 0.0, 1.0)
    w = w * w * (3.0 - 2.0 * w)
    turned = (points - [4.5, 0.0, 0.0]) @ rotation([0, 0, 1], angle).T + [4.5, 0.0, 0.0]
    return (1.0 - w)[:, None] * points + w[:, None] * turned


def test_auto_height_mode_takes_scale_safe_heights_where_absolute_ones_collapse_a_coarse_tube():
    from pyramid_warp import scenes

    coarse = scenes.tube_mesh(3, 32, 9.0, 1.0)  # RiggedSimple-like: three rings of long thin quads
    fine = scenes.tube_mesh(24, 24, 9.0, 1.0)
    auto = {name: pw.Deformer(*mesh) for name, mesh in (("coarse", coarse), ("fine", fine))}
    assert auto["coarse"].height_mode == "scale_safe" and auto["fine"].height_mode == "absolute"
    assert auto["coarse"].height_probe["absolute_strain"] > 2.0 * auto["coarse"].height_probe["input_strain"]
    # What the probe foresaw, on a kink it did not see (1 rad at the middle ring): absolute heights
    # collapse the coarse tube (3.7x its input's strain), the automatic choice does not (1.6x).
    points = coarse[0]
    q = bind_quality(*coarse)
    pose = hinge_bend(points, 1.0)
    absolute = pw.Deformer(*coarse, config=pw.SolverConfig(height_mode="absolute"))
    strain = {name: frame_quality(q, d.solve(pose))["strain_rms"] for name, d in (("absolute", absolute), ("auto", auto["coarse"]))}
    lbs = frame_quality(q, pose)["strain_rms"]
    assert strain["absolute"] > 3.0 * lbs and strain["auto"] < 0.5 * strain["absolute"], (strain, lbs)
    rest, counts, indices = meshes.icosphere(3)
    assert pw.Deformer(rest, counts, indices).height_mode == "absolute"
