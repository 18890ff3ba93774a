"""A frame that stays on the device: Deformer.solve(out=...) / launch agree with the host path, the
welding runs on the device, non-finite device input is still named, and a solved frame of the
pipeline copies one array of points (plus one small record) to the host: on CUDA, one copy into the
writer's buffer; on the CPU device, none (its kernels write the buffer)."""

from devices import ON_EVERY_DEVICE
import meshes
import numpy as np
import pytest
import warp as wp

import pyramid_warp as pw


def split_sphere():
    """A sphere with a split seam, so welding is not the identity."""
    return meshes.split_icosphere(2)[:3]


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
    last = len(points) - 1  # a seam copy: its welded vertex has a smaller id
    assert d.welding.representative[last] < last
    for bad in (np.nan, np.inf):
        pose = points.copy()
        pose[last, 1] = bad
        out = wp.zeros(len(points), dtype=wp.vec3f)
        d.solve(wp.array(pose.astype(np.float32), dtype=wp.vec3f), out=out)
        with pytest.raises(ValueError, match=f"input points: vertex {last} is not finite"):
            d.stats
    assert np.isfinite(d.solve(points)).all()  # and the next frame is fine


def test_a_solved_frame_copies_one_array_of_points_to_the_host(tmp_path, monkeypatch):
    """After the first frames (weights uploaded, rho estimated) the main thread reads nothing back but
    the frame's output points and their extent into a writer buffer and the small records (the frame record and the
    solver's control block and histories): no array is read back through ``numpy()``."""
    import threading

    from pyramid_warp import scenes
    from pyramid_warp.app import job as job_module
    from pyramid_warp.app.frame_loop import deform
    from pyramid_warp.app.options import DeformOptions

    scene = scenes.write_arm_scene(tmp_path / "arm.usda", frames=8)
    jobs, buffers, copies, reads, now = [], set(), [], [], {"t": 0.0}
    real_init, real_launch = job_module.SkinJob.__init__, job_module.SkinJob.launch
    real_copy, real_numpy = wp.copy, wp.array.numpy

    def init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        jobs.append(self)

    def launch(self, t, frame, target, host_points, **kwargs):  # host_points: the writer's buffer (its ring's, on CUDA)
        now["t"] = t
        buffers.add(id(host_points.packed))
        return real_launch(self, t, frame, target, host_points, **kwargs)

    def watched(t):
        return threading.current_thread() is threading.main_thread() and now["t"] >= 3.0

    def copy(dest, src, *args, **kwargs):
        if watched(now["t"]):
            copies.append((id(dest), dest.shape[0]))
        return real_copy(dest, src, *args, **kwargs)

    def numpy(self):
        if watched(now["t"]):
            reads.append(id(self))
        return real_numpy(self)

    monkeypatch.setattr(job_module.SkinJob, "__init__", init)
    monkeypatch.setattr(job_module.SkinJob, "launch", launch)
    monkeypatch.setattr(wp, "copy", copy)
    monkeypatch.setattr(wp.array, "numpy", numpy)
    deform(DeformOptions(input=scene, output=tmp_path / "out.usdc", device="cpu"))
    (job,) = jobs
    solver = job.deformer.solver
    # Two frames in flight: each has its own record and stats buffers (SkinJob.launch).
    records = {id(job.output.record_host)} | {id(slot.record_host) for slot in job._slots}
    mirrors = {id(solver._control_host), id(solver._residuals_host), id(solver._energies_host)}
    mirrors |= {id(a) for slot in job._slots for a in slot.step.host}
    frames = 6  # frames 3 to 8
    to_buffers = [n for dest, n in copies if dest in buffers]
    one_copy = 0 if wp.get_device(job.deformer.device).is_cpu else 1  # on the CPU the kernels write the buffer
    assert to_buffers == [job.skin.num_points + 2] * frames * one_copy  # the points and their extent, in one copy
    assert len([dest for dest, _ in copies if dest in records]) == frames
    assert set(reads) <= records | mirrors, "a solved frame read a device array back"


@ON_EVERY_DEVICE
def test_a_dynamic_frame_enqueues_its_substeps_without_waiting(tmp_path, monkeypatch, device):
    """A dynamic frame with substeps (and a collider) is enqueued without any wait or read-back: its
    substeps, pass 1 in each, the state update and the report's figures; the frame's wait then reads
    back the output points (and their extent) into a writer buffer and small records only (the frame record, the
    substeps' control blocks and histories, the dynamics figures, the collision counters)."""
    import threading

    from pyramid_warp import scenes
    from pyramid_warp.app import job as job_module
    from pyramid_warp.app.frame_loop import deform
    from pyramid_warp.app.options import DeformOptions

    scene = scenes.write_belly_scene(tmp_path / "belly.usda", frames=8)
    jobs, buffers, copies, reads, waits, phase = [], set(), [], [], [], {"t": 0.0, "launching": False}
    real_init, real_launch = job_module.SkinJob.__init__, job_module.SkinJob.launch
    real_copy, real_numpy, real_sync = wp.copy, wp.array.numpy, wp.synchronize_device

    def init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        jobs.append(self)

    def launch(self, t, frame, target, host_points, **kwargs):  # host_points: the writer's buffer (its ring's, on CUDA)
        phase.update(t=t, launching=True)
        buffers.add(id(host_points.packed))
        try:
            return real_launch(self, t, frame, target, host_points, **kwargs)
        finally:
            phase["launching"] = False

    def watched():
        return threading.current_thread() is threading.main_thread() and phase["t"] >= 3.0

    def copy(dest, src, *args, **kwargs):
        if watched():
            copies.append((id(dest), dest.shape[0]))
        return real_copy(dest, src, *args, **kwargs)

    def numpy(self):
        if watched():
            reads.append((id(self), phase["launching"]))
        return real_numpy(self)

    def synchronize_device(*args, **kwargs):
        if watched():
            waits.append(phase["launching"])
        return real_sync(*args, **kwargs)

    monkeypatch.setattr(job_module.SkinJob, "__init__", init)
    monkeypatch.setattr(job_module.SkinJob, "launch", launch)
    monkeypatch.setattr(wp, "copy", copy)
    monkeypatch.setattr(wp.array, "numpy", numpy)
    monkeypatch.setattr(wp, "synchronize_device", synchronize_device)
    report = deform(DeformOptions(input=scene, output=tmp_path / "out.usdc", device=device, state_every=0,
                                  settings={"dynamics": True, "dynamics_substeps": 3}))  # (a state file reads the state)
    (job,) = jobs
    rows = [row["meshes"]["/Belly/Skin"] for row in report["per_frame"]]
    assert all(r["dynamics"]["substeps"] == 3 and not r["rollbacks"] for r in rows)
    assert sum(r["collisions"]["pass1_resolved"] + r["collisions"]["pass2_resolved"] for r in rows[2:]) > 0
    solver, stepper = job.deformer.solver, job.deformer.dynamics_stepper
    small = {id(job.output.record_host), id(solver._control_host), id(solver._residuals_host), id(solver._energies_host),
             id(stepper._measure_host)} | {id(a) for a in job.collisions._report_host}
    small |= {id(a) for slot in stepper._records.host_slots for a in slot}
    frames = 6  # frames 3 to 8
    one_copy = 0 if wp.get_device(device).is_cpu else 1  # on the CPU the kernels write the buffer
    assert [n for dest, n in copies if dest in buffers] == [job.skin.num_points + 2] * frames * one_copy
    assert not any(launching for _, launching in reads) and not any(waits), "a frame waited while enqueued"
    # The writer's host buffers are read where it authors them (on this thread, inline, on CUDA).
    assert {array for array, _ in reads} <= small | buffers, "a dynamic frame read a device array back"
