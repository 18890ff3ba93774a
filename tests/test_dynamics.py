"""Dynamics about the animated input: follow, rest, stop-and-settle (lag, envelope decay against the
damping ratio), gravity sag, lumped masses, the stability matrix, substep convergence, and the
energy-growth test of the report."""

from __future__ import annotations

import itertools
import math

import meshes
import numpy as np
import pytest

import pyramid_warp as pw
from pyramid_warp.solver.dynamics import (
    DynamicsModel,
    energy_grew,
    vertex_areas,
)


def diagonal(points) -> float:
    return float(np.linalg.norm(np.ptp(np.asarray(points), axis=0)))


def dynamic(mesh, **settings):
    """A dynamic deformer with the constraint set these mechanics tests were written for (pyramid,
    attraction, inertia; absolute heights): the production defaults are tested on shots."""
    points, counts, indices = mesh
    return pw.Deformer(points, counts, indices, config=meshes.pyramid_config(dynamics=True, **settings))


def run(d, poses, maps=None):
    """Step ``d`` through ``poses`` (with ``maps``, a PaintedMaps); per frame the output and the
    report's measures."""
    outputs, measures = [], []
    for pose in poses:
        outputs.append(d.solve(pose, maps=maps))
        measures.append(d.dynamics_stepper.frame_measures())
    return np.array(outputs), measures


def rotation_z(degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def stop_and_settle(points, frames: int, moving: int = 8, step: float = 0.15):
    """The blob translated fast along x for ``moving`` frames, then still."""
    return [points + [step * min(f, moving), 0.0, 0.0] for f in range(frames)]


def backward_euler_decay(omega: float, decay: float, h: float) -> tuple[float, float]:
    """(decay rate, angular frequency) per second of backward Euler on x'' = -omega^2 x - 2 decay x'
    with step h: the eigenvalues of its 2x2 step map."""
    d = 1.0 + 2.0 * decay * h + (omega * h) ** 2
    step = np.array([[1.0 - (omega * h) ** 2 / d, h / d], [-omega ** 2 * h / d, 1.0 / d]])
    lam = np.linalg.eigvals(step)[0]
    return -math.log(abs(lam)) / h, abs(math.atan2(lam.imag, lam.real)) / h


def envelope_fit(signal: np.ndarray, dt: float) -> tuple[float, float]:
    """(decay rate, angular frequency) of a damped oscillation: a line through the log of its
    successive extrema, and the mean spacing of the extrema (half periods)."""
    s = np.asarray(signal)
    peaks = [i for i in range(1, len(s) - 1) if abs(s[i]) >= abs(s[i - 1]) and abs(s[i]) > abs(s[i + 1])
             and np.sign(s[i]) != 0]
    # Sub-sample each extremum with a parabola through its neighbours.
    times, values = [], []
    for i in peaks:
        a, b, c = abs(s[i - 1]), abs(s[i]), abs(s[i + 1])
        shift = 0.5 * (a - c) / (a - 2.0 * b + c) if a - 2.0 * b + c != 0.0 else 0.0
        times.append((i + shift) * dt)
        values.append(b - 0.25 * (a - c) * shift)
    slope = np.polyfit(times, np.log(values), 1)[0]
    return -slope, math.pi / np.mean(np.diff(times))


# ----------------------------------------------------------------------------- follow and rest


def test_follow_one_everywhere_equals_the_animation():
    mesh = meshes.icosphere(2)
    points = mesh[0]
    poses = [points @ rotation_z(7.0 * f).T * [1.0 + 0.05 * f, 1.0, 1.0] + [0.3 * f, 0.0, 0.0] for f in range(24)]
    for follow in ({"follow": 1.0}, {}):
        d = dynamic(mesh, time_step=1.0 / 24.0, **follow)
        maps = None if follow else pw.PaintedMaps(follow=np.ones(len(points)))
        outputs, _ = run(d, poses, maps)
        error = max(np.abs(out - pose).max() / diagonal(pose) for out, pose in zip(outputs, poses))
        assert error < 1e-6


def test_input_at_rest_for_1000_frames_neither_drifts_nor_gains_energy():
    mesh = meshes.icosphere(1)
    # A rigidly moved rest pose held still: the pyramid coordinates are satisfied there.
    pose = mesh[0] @ rotation_z(30.0).T + [5.0, -2.0, 1.0]
    d = dynamic(mesh, time_step=1.0 / 24.0, iterations=8)
    outputs, measures = run(d, [pose] * 1000)
    drift = np.linalg.norm(outputs - pose, axis=2).max()
    assert drift < 1e-6 * diagonal(pose)
    energies = np.array([m["jiggle_energy"] for m in measures])
    assert np.all(np.isfinite(energies))
    assert energies[100:].max() <= max(energies[:100].max(), 1e-30)  # nothing gained late
    assert not any(energy_grew(a, b, energies.max()) for a, b in zip(measures, measures[1:]))


def test_the_report_figures_reduced_on_the_device_match_a_float64_host_reference():
    """Per frame, the device-reduced dynamics figures equal the float64 host reference (the state
    read back) to round-off, with a painted follow map, masses and two substeps."""
    import reference
    from pyramid_warp.kernels import dynamics as KD

    mesh = meshes.icosphere(2)
    points = mesh[0]
    n = len(points)
    rng = np.random.default_rng(3)
    follow = np.where(points[:, 1] < -0.5, 1.0, 0.3 * rng.random(n))
    mass = 0.5 + rng.random(n)
    d = dynamic(mesh, time_step=1.0 / 24.0, dynamics_substeps=2, iterations=12)
    for f, pose in enumerate(stop_and_settle(points, 6, moving=4)):
        d.solve(pose * [1.0 + 0.05 * f, 1.0, 1.0], maps=pw.PaintedMaps(follow=follow, mass=mass))
        stepper, state, weights = d.dynamics_stepper, d.dynamic_state, d.solver.weights
        expected = reference.dynamics_measures(
            d.dynamics_model.mass, d.dynamics_model.attraction, weights.inertia, weights.locked,
            state.position.numpy(), state.velocity.numpy(), stepper.frame_input.numpy(),
            stepper.frame_start.input_previous.numpy(), stepper.output.numpy(), stepper.inertia_target.numpy(),
            d.dynamics_model.time_step)
        record = stepper._measure_host.numpy()
        for name in expected:
            got = float(record[getattr(KD, f"MEASURE_{name.upper()}")])
            assert got == pytest.approx(expected[name], rel=1e-12, abs=1e-300), (f, name)
        measures = stepper.frame_measures()
        assert measures["lag_share"] == pytest.approx(expected["lag"] / expected["diagonal"], rel=1e-12)
        assert measures["input_motion"] == pytest.approx(expected["motion"] / expected["diagonal"], rel=1e-12)
        assert measures["kinetic_energy"] == pytest.approx(expected["kinetic"], rel=1e-12)
    assert measures["lag"] > 1e-3 and measures["kinetic_energy"] > 0.0


# ----------------------------------------------------------------------------- stop and settle


def test_stop_and_settle_lags_jiggles_at_the_damping_ratio_and_keeps_the_painted_region():
    mesh = meshes.icosphere(1)
    points = mesh[0]
    diag = diagonal(points)
    follow = (points[:, 1] < points[:, 1].min() + np.ptp(points[:, 1]) / 3.0).astype(float)  # bottom third
    free = follow == 0.0
    frequency, zeta, substeps, h = 2.0, 0.1, 4, 1.0 / 24.0
    d = dynamic(mesh, time_step=h, dynamics_substeps=substeps, jiggle_frequency=frequency, jiggle_damping=zeta)
    poses = stop_and_settle(points, 64)
    outputs, measures = run(d, poses, pw.PaintedMaps(follow=follow))

    # The painted follow region never leaves the animation.
    held = max(np.linalg.norm(out[~free] - pose[~free], axis=1).max() for out, pose in zip(outputs, poses))
    assert held < 1e-6 * diag
    # The free region lags visibly while the input moves.
    offsets = np.array([(out[free] - pose[free]).mean(axis=0)[0] for out, pose in zip(outputs, poses)])
    assert offsets[1:8].min() < -1e-3 * diag
    assert max(m["lag_share"] for m in measures[1:8]) > 1e-3

    # After the stop the jiggle decays at the rate the damping ratio predicts: the envelope of
    # exp(-zeta omega t) as backward Euler integrates it at this step (its numerical damping
    # vanishes with the step: the next test).  The shape term may stiffen the mode (the follow
    # region holds the blob's base) but adds no damping: predict at the measured frequency.
    omega = 2.0 * math.pi * frequency
    measured_decay, measured_frequency = envelope_fit(offsets[9:], h)
    grid = np.linspace(omega, 4.0 * omega, 3000)
    predicted = [backward_euler_decay(w, zeta * omega, h / substeps) for w in grid]
    best = int(np.argmin([abs(p[1] - measured_frequency) for p in predicted]))
    assert measured_decay == pytest.approx(predicted[best][0], rel=0.05)
    # and the jiggle is gone by the end.
    assert abs(offsets[-1]) < 0.05 * abs(offsets[9:]).max()


def test_with_the_defaults_the_blob_has_settled_50_frames_after_the_stop():
    # The seed's failure: half the diagonal off its input 50 frames after the stop.
    mesh = meshes.icosphere(1)
    points = mesh[0]
    follow = (points[:, 1] < points[:, 1].min() + np.ptp(points[:, 1]) / 3.0).astype(float)
    poses = stop_and_settle(points, 8 + 50)
    outputs, measures = run(dynamic(mesh, time_step=1.0 / 24.0), poses, pw.PaintedMaps(follow=follow))
    assert max(m["lag_share"] for m in measures[1:9]) > 1e-3  # it did lag while moving
    assert measures[-1]["lag_share"] < 1e-4


def test_a_free_blob_decays_at_exactly_the_damping_ratio_as_substeps_shrink():
    mesh = meshes.icosphere(1)
    frequency, zeta, h = 1.5, 0.2, 1.0 / 24.0
    omega = 2.0 * math.pi * frequency
    decays = []
    for substeps in (2, 8):
        # The integrator alone: without the shape term one sweep solves each step exactly.
        d = dynamic(mesh, time_step=h, dynamics_substeps=substeps, jiggle_frequency=frequency, jiggle_damping=zeta,
                    iterations=1, solver="jacobi", pyramid_weight=0.0)
        outputs, _ = run(d, stop_and_settle(mesh[0], 72))
        offsets = (outputs - np.array(stop_and_settle(mesh[0], 72))).mean(axis=1)[:, 0]
        decay, measured_frequency = envelope_fit(offsets[9:], h)
        expected, expected_frequency = backward_euler_decay(omega, zeta * omega, h / substeps)
        assert decay == pytest.approx(expected, rel=0.03)
        assert measured_frequency == pytest.approx(expected_frequency, rel=0.03)
        decays.append(decay)
    # Backward Euler's numerical damping vanishes with the step: toward zeta * omega.
    assert abs(decays[1] - zeta * omega) < 0.5 * abs(decays[0] - zeta * omega)


def test_gravity_is_off_by_default_and_sags_by_g_over_omega_squared():
    mesh = meshes.icosphere(1)
    pose = mesh[0]
    still, _ = run(dynamic(mesh, time_step=1.0 / 24.0), [pose] * 48)
    assert np.abs(still[-1] - pose).max() < 1e-6
    g, frequency = 9.81, 2.0
    d = dynamic(mesh, time_step=1.0 / 24.0, gravity=g, jiggle_frequency=frequency, jiggle_damping=1.0)
    outputs, _ = run(d, [pose] * 96)
    sag = (pose - outputs[-1]).mean(axis=0)[1]  # up is +y
    assert sag == pytest.approx(g / (2.0 * math.pi * frequency) ** 2, rel=1e-3)


def test_lumped_masses_are_density_times_vertex_area():
    points, counts, indices = meshes.bumpy_grid(7, quads=True, size=2.0)
    points[:, 2] = 0.0  # flat: 4 square units
    areas = vertex_areas(points, counts, indices)
    assert areas.sum() == pytest.approx(4.0, rel=1e-12)
    assert areas[0] == pytest.approx(areas.max() / 4.0)  # a corner holds a quarter of an interior share
    points, counts, indices = meshes.icosphere(2)
    import trimesh

    areas = vertex_areas(points, counts, indices)
    assert areas.sum() == pytest.approx(trimesh.Trimesh(points, indices.reshape(-1, 3)).area, rel=1e-12)
    d = dynamic((points, counts, indices), time_step=1.0 / 24.0, density=2.0, mass=1.0)
    density_map = np.where(points[:, 0] > 0.0, 3.0, 1.0)
    d.solve(points, maps=pw.PaintedMaps(density=density_map))
    np.testing.assert_allclose(d.dynamics_model.mass, 2.0 * density_map * areas, rtol=1e-12)
    with pytest.raises(ValueError, match="density"):
        d.constraint_weights(pw.PaintedMaps(density=-np.ones(len(points))), time_step=1.0 / 24.0)


# ----------------------------------------------------------------------------- stability and convergence


STABILITY_SCENE_FRAMES = 16


def stability_poses(points):
    """Rigid motion (a turn and a slide) for 6 frames, then still: no shape change to settle."""
    moved = [points @ rotation_z(10.0 * min(f, 6)).T + [0.2 * min(f, 6), 0.0, 0.0] for f in range(STABILITY_SCENE_FRAMES)]
    return moved, 0.2 * 6 + diagonal(points) * math.sin(math.radians(30.0))


# Every corner of the matrix (h 1/1000..1/12 s, f 0.1..100 Hz, zeta 0..2, mass 1e-6..1e6), the
# defaults, and the middle of every axis.
STABILITY_MATRIX = list(itertools.product([1.0 / 1000.0, 1.0 / 12.0], [0.1, 100.0], [0.0, 2.0], [1e-6, 1e6])) + [
    (1.0 / 24.0, 4.0, 0.5, 1e-3), (1.0 / 100.0, 3.0, 1.0, 1.0), (1.0 / 24.0, 30.0, 0.0, 1e3), (1.0 / 12.0, 1.0, 0.2, 1e-4)]


@pytest.mark.parametrize("h, frequency, zeta, mass", STABILITY_MATRIX)
def test_stability_matrix_stays_finite_with_bounded_energy(h, frequency, zeta, mass):
    mesh = meshes.icosphere(1)
    poses, travel = stability_poses(mesh[0])
    d = dynamic(mesh, time_step=h, jiggle_frequency=frequency, jiggle_damping=zeta, mass=mass)
    outputs, measures = run(d, poses)
    assert np.all(np.isfinite(outputs))
    assert max(m["lag"] for m in measures) <= 2.0 * travel + 1e-6  # never further than twice the motion
    energies = np.array([m["jiggle_energy"] for m in measures])
    assert np.all(np.isfinite(energies))
    # Once the input stands still, the energy never rises (passive, damped system) beyond what
    # float32 round-off of the positions can add.
    rest, noise = energies[7:], measures[-1]["noise_energy"]
    assert np.all(rest[1:] <= rest[:-1] * (1.0 + 1e-3) + noise)
    assert not any(energy_grew(a, b, energies.max()) for a, b in zip(measures, measures[1:]))


def test_more_substeps_converge_toward_the_finest():
    mesh = meshes.icosphere(1)
    poses = stop_and_settle(mesh[0], 12, moving=6, step=0.1)

    def result(substeps):
        d = dynamic(mesh, time_step=1.0 / 24.0, dynamics_substeps=substeps, jiggle_frequency=3.0, jiggle_damping=0.3,
                    iterations=30, precision="float64")
        return run(d, poses, pw.PaintedMaps(follow=(mesh[0][:, 1] < -0.5).astype(float)))[0]

    finest = result(16)
    errors = [np.abs(result(s) - finest).max() for s in (1, 2, 4, 8)]
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.25 * errors[0]  # first order: about halved per doubling


# ----------------------------------------------------------------------------- the report's energy test


def test_energy_growth_is_flagged_only_at_rest():
    still = {"jiggle_energy": 1.0, "input_motion": 0.0, "noise_energy": 1e-8}

    def now(energy, motion=0.0, noise=1e-8):
        return {"jiggle_energy": energy, "input_motion": motion, "noise_energy": noise}

    assert energy_grew(still, now(1.01), 1.0)
    assert not energy_grew(still, now(0.99), 1.0)
    assert not energy_grew(still, now(2.0, motion=1e-3), 2.0)  # the input pumps energy in
    assert not energy_grew(still, now(1.0 + 1e-6), 1.0)  # relative noise
    assert not energy_grew(still, now(1.5, noise=1.0), 1.5)  # below what round-off can add
    assert energy_grew(still, now(float("nan")), 1.0)
    assert not energy_grew(None, now(5.0), 5.0)


def test_dynamics_model_weights_follow_from_frequency_and_damping_ratio():
    config = pw.SolverConfig(dynamics=True, jiggle_frequency=2.0, jiggle_damping=0.25, mass=0.5)
    from pyramid_warp.solver.dynamics import build_dynamics_model

    model = build_dynamics_model(config, np.ones(3), 1.0 / 24.0, pw.PaintedMaps(jiggle_frequency=np.array([1.0, 2.0, 0.5])))
    omega = 2.0 * math.pi * 2.0 * np.array([1.0, 2.0, 0.5])
    np.testing.assert_allclose(model.attraction, 0.5 * omega ** 2)
    np.testing.assert_allclose(model.damping, 2.0 * 0.25 * 0.5 * omega)
    assert isinstance(model, DynamicsModel) and model.step == pytest.approx(1.0 / 24.0)
    with pytest.raises(ValueError, match="jiggle_frequency"):
        pw.SolverConfig(jiggle_frequency=0.0)
    with pytest.raises(ValueError, match="substeps"):
        pw.SolverConfig(dynamics_substeps=0)


def test_a_bad_first_frame_leaves_no_state_behind():
    import warp as wp

    mesh = meshes.icosphere(1)
    d = dynamic(mesh, time_step=1.0 / 24.0, dynamics_substeps=2)
    bad = mesh[0].copy()
    bad[5, 1] = np.inf
    with pytest.raises(ValueError, match="vertex 5"):
        d.solve(wp.array(bad.astype(np.float32), dtype=wp.vec3f))  # found on the device, mid-step
    out = d.solve(mesh[0])
    assert np.abs(out - mesh[0]).max() < 1e-6  # started afresh from the good pose
