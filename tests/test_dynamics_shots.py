"""Dynamic shots through ``deform``: CesiumMan with the defaults, a collider hitting a jiggling
belly (and a fast one met by every substep at its time), rolled-back frames (stepped again from
their start, or carried with the state following), resuming from saved state bit for bit, the prim
switches and painted follow map, refused frame ranges and state files, and the on-screen warnings."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt
from usd_test_helpers import asset, composed_world_points, diagonal, layer_samples, write_sheet_stage

from pyramid_warp import scenes
from pyramid_warp.app import shot_state
from pyramid_warp.app.frame_loop import deform
from pyramid_warp.app.options import DeformOptions
from pyramid_warp.app.fallback import FALLBACK_ITERATION_FACTOR
from pyramid_warp.app.job import SkinJob
from pyramid_warp.app.report import report_summary_lines
from pyramid_warp.cli import main
from pyramid_warp.errors import InputError

CESIUM_MESH = "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3/Cesium_Man_2"


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scenes")
    scenes.write_all(folder)
    return folder


# ----------------------------------------------------------------------------- real character


def test_cesium_man_with_dynamics_and_defaults_is_alive_but_never_trails(tmp_path):
    source = asset("CesiumMan.usdz")
    report = deform(DeformOptions(input=source, output=tmp_path / "cm.usdc", meshes=(CESIUM_MESH,), device="cpu",
                                  settings={"dynamics": True, "non_manifold": "freeze"}))
    skinned, preview = Usd.Stage.Open(str(source)), Usd.Stage.Open(report["preview"])
    deviations = []
    for t in range(1, 49, 3):
        expected = composed_world_points(skinned, CESIUM_MESH, t)  # UsdSkel's own skinning
        out = composed_world_points(preview, CESIUM_MESH, t)
        deviations.append(np.linalg.norm(out - expected, axis=1).max() / diagonal(expected))
    assert max(deviations) > 1e-4  # visibly alive
    assert max(deviations) < 0.03  # never more than a few percent
    summary = report["summary"]["dynamics"][CESIUM_MESH]
    assert summary["max_lag_share"] < 0.03 and not summary["frames_energy_grew"]
    # The report's lag is the deviation measured here (its frames include the ones sampled).
    assert summary["max_lag_share"] >= max(deviations) * (1.0 - 1e-3)
    assert all(row["residual"] < 1e-4 for row in report["per_frame"])


# ----------------------------------------------------------------------------- collisions


def test_a_collider_hitting_a_jiggling_belly_never_enters_it(scene_dir, tmp_path):
    scene = scene_dir / "belly.usda"
    settings = {"dynamics": True, "jiggle_frequency": 3.0, "jiggle_damping": 0.2}
    report = deform(DeformOptions(input=scene, output=tmp_path / "b.usdc", device="cpu", settings=settings))
    static = deform(DeformOptions(input=scene, output=tmp_path / "s.usdc", device="cpu"))
    stage, preview, still = (Usd.Stage.Open(str(p)) for p in (scene, report["preview"], static["preview"]))
    pusher = stage.GetPrimAtPath("/Belly/Pusher")
    radius = UsdGeom.Sphere(pusher).GetRadiusAttr().Get()
    thickness = pusher.GetAttribute("pyramid:thickness").Get()
    jiggle, touched = 0.0, 0
    for t in range(1, 25):
        centre = np.array(UsdGeom.Xformable(pusher).ComputeLocalToWorldTransform(t).ExtractTranslation())
        out = composed_world_points(preview, "/Belly/Skin", t)
        distance = np.linalg.norm(out - centre, axis=1)
        assert distance.min() >= radius + thickness * 0.99, t  # outside the sphere and its thickness
        touched += int(np.sum(distance < radius + 2.0 * thickness))
        jiggle = max(jiggle, np.abs(out - composed_world_points(still, "/Belly/Skin", t)).max())
    assert touched > 0  # the collider did press on the skin
    assert jiggle > 1e-3 * diagonal(out)  # and the skin moved dynamically, not quasi-statically
    rows = [row["meshes"]["/Belly/Skin"] for row in report["per_frame"]]
    assert sum(r["collisions"]["pass1_resolved"] + r["collisions"]["pass2_resolved"] for r in rows) > 0
    assert max(r["collisions"]["max_penetration"] for r in rows) <= 1e-6


def sweeping_belly(folder, collider: str = "sphere") -> tuple:
    """(path, stage) of the belly scene with its pusher sweeping across the jiggling sheet at 3 units
    a frame (its radius: a fast collider), 0.2 above the sheet's base, pressing into the bulge: a
    ``"sphere"`` moved by its transform, or a ``"mesh"`` (icosphere) whose time-sampled points move
    and breathe (a deforming collider)."""
    scene = scenes.write_belly_scene(folder / f"sweep_{collider}.usda", frames=12, collider=collider)
    stage = Usd.Stage.Open(str(scene))
    pusher = stage.GetPrimAtPath("/Belly/Pusher")
    (translate,) = UsdGeom.Xformable(pusher).GetOrderedXformOps()
    translate.GetAttr().Clear()
    centre = [np.array([-12.0 + 3.0 * (f - 1), 3.2, 0.0]) for f in range(1, 13)]
    if collider == "sphere":
        for f, c in enumerate(centre, start=1):
            translate.Set(Gf.Vec3d(*c), f)
    else:
        translate.Set(Gf.Vec3d(0.0, 0.0, 0.0))
        points = UsdGeom.Mesh(pusher).GetPointsAttr()
        rest = np.array(points.Get(), dtype=np.float64)
        for f, c in enumerate(centre, start=1):
            points.Set(Vt.Vec3fArray.FromNumpy((rest * (1.0 + 0.05 * math.sin(f)) + c).astype(np.float32)), f)
    stage.GetRootLayer().Save()
    return scene, stage


@pytest.mark.parametrize("collider, converged", [("sphere", 0.1), ("mesh", 0.3)])
def test_a_fast_collider_meets_every_dynamics_substep_at_its_own_time(tmp_path, collider, converged):
    """Every substep meets the collider where it is at the substep's time: no substep count lets it
    in, and the frames converge, as substeps grow, to a run solved at eight steps a frame (the
    collider and the input sampled there), which a per-frame collision pass would not (its substeps
    all meet the frame's end pose: the skin is struck ahead of time, harder with more substeps).  The
    faceted, deforming mesh converges more slowly (largest differences 0.60, 0.41, 0.24, 0.14 against
    the sphere's 0.67, 0.37, 0.20, 0.029); with the momentum prediction resolved by pass 2 alone (a
    static test at the substep's pose), the mesh left the skin up to 0.25 inside it."""
    scene, stage = sweeping_belly(tmp_path, collider)
    pusher = stage.GetPrimAtPath("/Belly/Pusher")
    thickness = pusher.GetAttribute("pyramid:thickness").Get()

    def outside(points, t) -> bool:
        """Outside the sphere and its thickness; outside the (convex) icosphere's face planes."""
        if collider == "sphere":
            centre = np.array(UsdGeom.Xformable(pusher).ComputeLocalToWorldTransform(t).ExtractTranslation())
            radius = UsdGeom.Sphere(pusher).GetRadiusAttr().Get()
            return np.linalg.norm(points - centre, axis=1).min() >= radius + 0.99 * thickness
        mesh = UsdGeom.Mesh(pusher)
        corners = np.array(mesh.GetPointsAttr().Get(t))[np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        normals *= np.sign(np.einsum("fk,fk->f", normals, corners[:, 0] - corners.reshape(-1, 3).mean(axis=0)))[:, None]
        depth = (np.einsum("fk,fk->f", normals, corners[:, 0])[None, :] - points @ normals.T).min(axis=1)
        return depth.max() <= 1e-4
    settings = {"dynamics": True, "jiggle_frequency": 3.0, "jiggle_damping": 0.2, "preroll_frames": 0}

    def run(name, frames=None, **more):
        report = deform(DeformOptions(input=scene, output=tmp_path / f"{name}.usdc", device="cpu", frames=frames,
                                      settings={**settings, **more}))
        preview = Usd.Stage.Open(report["preview"])
        rows = [row["meshes"]["/Belly/Skin"] for row in report["per_frame"]]
        return {t: composed_world_points(preview, "/Belly/Skin", t) for t in range(1, 13)}, rows

    fine, _ = run("fine", frames="1:12x0.125")
    errors = []
    for substeps in (1, 2, 4, 8):
        out, rows = run(f"s{substeps}", dynamics_substeps=substeps)
        for t, points in out.items():
            assert outside(points, t), (substeps, t)
        assert sum(r["collisions"]["pass1_resolved"] + r["collisions"]["pass2_resolved"] for r in rows) > 0
        assert not any(r["rollbacks"] for r in rows)
        errors.append(max(np.abs(out[t] - fine[t]).max() for t in out))
    assert errors[0] > 1e-2 * diagonal(fine[1])  # the substeps matter here
    assert all(b < a for a, b in itertools.pairwise(errors)), errors
    assert errors[-1] < converged * errors[0], errors


# ----------------------------------------------------------------------------- rolled-back frames


def saved_state(output) -> dict:
    """The dynamics state saved beside ``output`` at the end of its run (its one mesh's)."""
    _, skins = shot_state.load_state(shot_state.state_paths(output))
    (record,) = skins.values()
    return record


#: A rho that makes Chebyshev ring on the arm, read by a safeguard that takes any rise for divergence:
#: every solve it starts rolls back.
HOSTILE = {"rho": 0.9999, "divergence_ratio": 1.0}


def hostile_and_safe_runs(scene, tmp_path, base: dict, frames: str) -> tuple[dict, dict]:
    """The reports of ``scene`` solved with ``base`` and the HOSTILE settings, and with the plain
    sweeps (and iterations) the fallback re-solves with."""
    hostile = deform(DeformOptions(input=scene, output=tmp_path / "h.usdc", device="cpu", frames=frames,
                                   settings={**base, **HOSTILE}))
    iterations = FALLBACK_ITERATION_FACTOR * hostile["meshes"][0]["settings"]["iterations"]
    safe = deform(DeformOptions(input=scene, output=tmp_path / "s.usdc", device="cpu", frames=frames,
                                settings={**base, "solver": "jacobi", "iterations": iterations}))
    return hostile, safe


def test_a_rolled_back_dynamic_frame_is_stepped_again_from_its_start_like_a_safe_run(scene_dir, tmp_path):
    """A hostile rho, read by a safeguard that takes any rise for divergence, rolls back every frame
    (from frame 3: the first pose is not the rest pose, so the first frame moves too; that rho makes
    Chebyshev ring on this arm, which the default ratio lets converge); each is stepped again from
    the state it started from with plain sweeps (which read only a tenfold rise), so the shot, its
    state and its report are exactly those of a run solved with those sweeps throughout."""
    scene = scene_dir / "arm.usda"
    hostile, safe = hostile_and_safe_runs(scene, tmp_path, {"dynamics": True, "dynamics_substeps": 2, "preroll_frames": 0}, "3:14")
    rows = [row["meshes"]["/Arm/Body"] for row in hostile["per_frame"]]
    assert all(r["rollbacks"] > 0 and r["fallback"].startswith("re-solved") for r in rows)
    assert layer_samples(hostile["output"]) == layer_samples(safe["output"])
    a, b = saved_state(hostile["output"]), saved_state(safe["output"])
    for name in ("position", "velocity", "input_previous"):
        assert np.array_equal(a[name], b[name]), name
    for x, y in zip(rows, (row["meshes"]["/Arm/Body"] for row in safe["per_frame"])):
        assert x["dynamics"] == y["dynamics"]


def hostile_safe(self):
    """A fallback deformer with the job's own (hostile) settings: its re-solve rolls back too."""
    if self._safe_deformer is None:
        self._safe_deformer = self.deformer.with_loop_settings()
    return self._safe_deformer


def test_rolled_back_preroll_steps_are_stepped_again_and_reported(scene_dir, tmp_path, monkeypatch):
    """Preroll steps are checked like frames: with a hostile rho the first rolls back and is stepped
    again with plain sweeps, the first frame's row accounts for the preroll, and the shot ends where a
    safe run's does; when the re-solve rolls back too, the first frame is reported as not settled
    (the shot starts from a rolled-back state)."""
    scene = scene_dir / "arm.usda"
    base = {"dynamics": True, "dynamics_substeps": 2, "preroll_frames": 4}
    hostile, safe = hostile_and_safe_runs(scene, tmp_path, base, "3:5")
    first = hostile["per_frame"][0]["meshes"]["/Arm/Body"]
    assert first["preroll"]["steps"] == 4 and first["preroll"]["rolled_back"] >= 1
    assert first["preroll"]["unsettled"] == 0 and first["rollbacks"] == 0
    assert safe["per_frame"][0]["meshes"]["/Arm/Body"]["preroll"] == {"steps": 4, "rolled_back": 0, "unsettled": 0}
    assert all("preroll" not in row["meshes"]["/Arm/Body"] for row in hostile["per_frame"][1:])
    assert hostile["summary"]["unsettled"] == []
    a, b = saved_state(hostile["output"]), saved_state(safe["output"])
    scale = np.abs(b["position"]).max()
    assert np.abs(a["position"] - b["position"]).max() <= 1e-4 * scale

    monkeypatch.setattr(SkinJob, "_safe", hostile_safe)
    stuck = deform(DeformOptions(input=scene, output=tmp_path / "u.usdc", device="cpu", frames="3:3",
                                 settings={**base, **HOSTILE}))
    row = stuck["per_frame"][0]["meshes"]["/Arm/Body"]
    assert row["preroll"]["unsettled"] >= 1 and row["rollbacks"] == 0
    assert [u["frames"] for u in stuck["summary"]["unsettled"]] == [[3.0]]


def test_a_frame_that_keeps_the_previous_displacement_sets_the_state_to_it(scene_dir, tmp_path, monkeypatch):
    """When the plain re-solve rolls back too (here: forced, by giving the fallback the same hostile
    settings: a rho that makes Chebyshev ring, read by a safeguard that takes any rise for
    divergence), the frame carries the previous frame's displacement, and the state follows that
    result: x = the output, v = (x - x_frame_start) / h, the frame's input as the previous input."""
    frames, starts = [], []
    original_launch, original_finish = SkinJob.launch, SkinJob.finish

    def launch(self, t, frame, target, host_points, **kwargs):
        started = self.deformer.dynamic_state.started
        starts.append(self.deformer.dynamic_state.position.numpy().astype(np.float64) if started else None)
        return original_launch(self, t, frame, target, host_points, **kwargs)

    def finish(self):
        row = original_finish(self)
        state, stepper = self.deformer.dynamic_state, self.deformer.dynamics_stepper
        frames.append({"row": row, "start": starts[-1],
                       "position": state.position.numpy().astype(np.float64),
                       "velocity": state.velocity.numpy().astype(np.float64),
                       "input_previous": state.input_previous.numpy(), "input": stepper.frame_input.numpy(),
                       "output": self.deformer.from_solver(self._previous_result.numpy().astype(np.float64)),
                       "h": stepper.model.time_step})
        return row

    monkeypatch.setattr(SkinJob, "_safe", hostile_safe)
    monkeypatch.setattr(SkinJob, "launch", launch)
    monkeypatch.setattr(SkinJob, "finish", finish)
    deform(DeformOptions(input=scene_dir / "arm.usda", output=tmp_path / "c.usdc", device="cpu", frames="3:10",
                         settings={"dynamics": True, "preroll_frames": 0, **HOSTILE}))
    carried = [f for f in frames if f["row"].get("fallback") == "kept the previous frame's displacement"]
    assert len(carried) >= len(frames) // 2
    for f in frames[1:]:  # one substep: v = (x - x_frame_start) / h whichever result was decided
        scale = np.abs(f["position"]).max()
        assert np.abs(f["output"] - f["position"]).max() <= 1e-6 * scale  # (welded order: no seams here)
        expected = (f["position"] - f["start"]) / f["h"]
        assert np.abs(f["velocity"] - expected).max() <= 1e-5 * max(np.abs(expected).max(), 1.0)
        assert np.array_equal(f["input_previous"], f["input"])


# ----------------------------------------------------------------------------- resume


class Interrupted(Exception):
    pass


def interrupted_run(monkeypatch, options: DeformOptions, at: float) -> None:
    """Run ``options`` until frame ``at`` raises (a killed farm job); nothing but the state is left."""
    original = SkinJob.launch

    def launch(self, t, frame, target, host_points, **kwargs):
        if t >= at:
            raise Interrupted(t)
        return original(self, t, frame, target, host_points, **kwargs)

    monkeypatch.setattr(SkinJob, "launch", launch)
    with pytest.raises(Interrupted):
        deform(options)
    monkeypatch.setattr(SkinJob, "launch", original)


def resume_matches_uninterrupted(monkeypatch, tmp_path, scene, device: str, settings: dict, at: float,
                                 authoring: str = "auto"):
    """``authoring`` applies to the interrupted and the resumed runs."""
    whole = deform(DeformOptions(input=scene, output=tmp_path / "whole.usdc", device=device, settings=settings,
                                 state_every=5))
    options = DeformOptions(input=scene, output=tmp_path / "resumed.usdc", device=device, settings=settings,
                            state_every=5, authoring=authoring)
    interrupted_run(monkeypatch, options, at)
    assert not (tmp_path / "resumed.usdc").exists()  # the interrupted run wrote no output
    paths = shot_state.state_paths(options.output)
    saved_time, _ = shot_state.load_state(paths)
    assert saved_time == 5.0 * math.floor((at - 1) / 5.0)
    resumed = deform(DeformOptions(input=scene, output=tmp_path / "resumed.usdc", device=device, settings=settings,
                                   state_every=5, resume=True, authoring=authoring))
    assert resumed["frames"]["resumed_after"] == saved_time
    assert f"resumed: frames up to {saved_time:g} come from the saved state" in "\n".join(report_summary_lines(resumed))
    a, b = layer_samples(whole["output"]), layer_samples(resumed["output"])
    assert a.keys() == b.keys()
    differing = [key for key in a if a[key] != b[key]]
    assert not differing, differing[:5]
    # The report of the resumed frames is the uninterrupted run's.
    tail = [row for row in whole["per_frame"] if row["time"] > saved_time]
    for x, y in zip(tail, resumed["per_frame"]):
        mx, my = next(iter(x["meshes"].values())), next(iter(y["meshes"].values()))
        assert mx["dynamics"] == my["dynamics"] and mx["residual"] == my["residual"]


def test_resume_reproduces_the_uninterrupted_run_exactly_on_the_cpu(scene_dir, tmp_path, monkeypatch):
    resume_matches_uninterrupted(monkeypatch, tmp_path, scene_dir / "arm.usda", "cpu",
                                 {"dynamics": True, "dynamics_substeps": 2}, at=17.0)


def test_a_shot_saved_and_resumed_through_a_writer_process_reproduces_the_uninterrupted_run(scene_dir, tmp_path,
                                                                                          monkeypatch):
    resume_matches_uninterrupted(monkeypatch, tmp_path, scene_dir / "arm.usda", "cpu", {"dynamics": True}, at=12.0,
                                 authoring="process")


def test_resume_with_collisions_reproduces_the_uninterrupted_run_exactly_on_the_cpu(scene_dir, tmp_path, monkeypatch):
    resume_matches_uninterrupted(monkeypatch, tmp_path, scene_dir / "belly.usda", "cpu", {"dynamics": True, "dynamics_substeps": 2},
                                 at=13.0)


@pytest.mark.cuda
def test_resume_reproduces_the_uninterrupted_run_exactly_on_cuda(scene_dir, tmp_path, monkeypatch):
    """The CPU cases above on cuda:0 (CUDA graphs replayed, pinned mirrors, substeps enqueued back to
    back): bit for bit.  Skipped where no CUDA device is present (conftest's ``cuda`` marker)."""
    for name, scene, settings, at in (("arm", "arm.usda", {"dynamics": True, "dynamics_substeps": 2}, 17.0),
                                      ("belly", "belly.usda", {"dynamics": True, "dynamics_substeps": 2}, 13.0)):
        folder = tmp_path / name
        folder.mkdir()
        resume_matches_uninterrupted(monkeypatch, folder, scene_dir / scene, "cuda:0", settings, at=at)


def test_a_finished_shot_extends_with_resume(scene_dir, tmp_path):
    settings = {"dynamics": True}
    scene = scene_dir / "arm.usda"
    whole = deform(DeformOptions(input=scene, output=tmp_path / "whole.usdc", device="cpu", settings=settings))
    deform(DeformOptions(input=scene, output=tmp_path / "part.usdc", device="cpu", settings=settings, frames="1:10"))
    extended = deform(DeformOptions(input=scene, output=tmp_path / "part.usdc", device="cpu", settings=settings,
                                    resume=True))
    assert layer_samples(whole["output"]) == layer_samples(extended["output"])


def test_resume_refuses_what_it_cannot_continue(scene_dir, tmp_path):
    scene = scene_dir / "arm.usda"
    output = tmp_path / "a.usdc"
    with pytest.raises(InputError, match="no saved state"):
        deform(DeformOptions(input=scene, output=output, device="cpu", settings={"dynamics": True}, resume=True))
    deform(DeformOptions(input=scene, output=output, device="cpu", settings={"dynamics": True}, frames="1:10"))
    with pytest.raises(InputError, match="other settings"):
        deform(DeformOptions(input=scene, output=output, device="cpu", resume=True,
                             settings={"dynamics": True, "jiggle_frequency": 2.0}))
    with pytest.raises(InputError, match="saved state is at frame 10"):
        deform(DeformOptions(input=scene, output=output, device="cpu", settings={"dynamics": True}, resume=True,
                             frames="12:20"))
    with pytest.raises(InputError, match="no deformed mesh has dynamics"):
        deform(DeformOptions(input=scene, output=output, device="cpu", resume=True))


# ----------------------------------------------------------------------------- frames and files


def test_dynamics_refuses_frame_ranges_that_skip_or_run_backwards(scene_dir, tmp_path):
    scene = scene_dir / "arm.usda"
    with pytest.raises(InputError, match="solved frames skip from 1 to 3"):
        deform(DeformOptions(input=scene, output=tmp_path / "a.usdc", device="cpu", frames="1:24x2",
                             settings={"dynamics": True}))
    with pytest.raises(InputError, match="stride must be positive"):
        deform(DeformOptions(input=scene, output=tmp_path / "a.usdc", device="cpu", frames="24:1x-1",
                             settings={"dynamics": True}))
    # Finer than a frame is fine: half-frame steps.
    report = deform(DeformOptions(input=scene, output=tmp_path / "a.usdc", device="cpu", frames="1:4x0.5",
                                  settings={"dynamics": True}, state_every=0))
    assert report["frames"]["solved_count"] == 7 and not (tmp_path / "a.pyramid-state.npz").exists()


def test_state_files_sit_beside_the_output_and_never_overwrite_the_input(scene_dir, tmp_path):
    paths = shot_state.state_paths(tmp_path / "shot.usdc")
    assert paths.state == (tmp_path / "shot.pyramid-state.npz").resolve()
    assert paths.frames == (tmp_path / "shot.pyramid-state.usdc").resolve()
    victim = tmp_path / "shot.pyramid-state.usdc"
    assert Sdf.Layer.FindOrOpen(str(scene_dir / "arm.usda")).Export(str(victim))
    before = victim.read_bytes()
    with pytest.raises(InputError, match="the dynamics state .* is the input .*; it would be overwritten"):
        deform(DeformOptions(input=victim, output=tmp_path / "shot.usdc", device="cpu", settings={"dynamics": True}))
    assert victim.read_bytes() == before and not (tmp_path / "shot.usdc").exists()
    with pytest.raises(InputError, match="the dynamics state .* and --report .* are the same file"):
        deform(DeformOptions(input=scene_dir / "arm.usda", output=tmp_path / "shot.usdc", device="cpu",
                             settings={"dynamics": True}, report=tmp_path / "shot.pyramid-state.npz"))


# ----------------------------------------------------------------------------- prim switches and maps


def test_the_prim_turns_dynamics_on_and_a_painted_follow_map_holds_the_animation(tmp_path):
    path = write_sheet_stage(tmp_path / "sheet.usda", frames=8)
    layer = Sdf.Layer.FindOrOpen(str(path))
    stage = Usd.Stage.Open(layer)
    prim = stage.GetPrimAtPath("/World/Sheet")
    prim.CreateAttribute("pyramid:dynamics", Sdf.ValueTypeNames.Bool, custom=True).Set(True)
    follow = np.zeros(25, np.float32)
    follow[:10] = 1.0
    UsdGeom.PrimvarsAPI(prim).CreatePrimvar("pyramid:follow", Sdf.ValueTypeNames.FloatArray,
                                            UsdGeom.Tokens.vertex).Set(Vt.FloatArray.FromNumpy(follow))
    layer.Save()
    report = deform(DeformOptions(input=path, output=tmp_path / "o.usdc", device="cpu",
                                  settings={"jiggle_frequency": 1.0}))
    assert report["meshes"][0]["settings"]["dynamics"] is True and "follow" in report["meshes"][0]["painted"]
    source, preview = Usd.Stage.Open(str(path)), Usd.Stage.Open(report["preview"])
    lagged = 0.0
    for t in range(1, 9):
        expected = composed_world_points(source, "/World/Sheet", t)
        out = composed_world_points(preview, "/World/Sheet", t)
        assert np.abs(out[:10] - expected[:10]).max() <= 1e-6 * diagonal(expected)
        lagged = max(lagged, np.abs(out[10:] - expected[10:]).max())
    assert lagged > 1e-3 * diagonal(expected)
    follow[3] = 1.5
    UsdGeom.PrimvarsAPI(prim).GetPrimvar("pyramid:follow").Set(Vt.FloatArray.FromNumpy(follow))
    layer.Save()
    with pytest.raises(InputError, match=r"primvars:pyramid:follow: vertex 3 has 1.5; values must be finite and in \[0, 1\]"):
        deform(DeformOptions(input=path, output=tmp_path / "o2.usdc", device="cpu"))


def test_the_summary_on_screen_warns_when_the_lag_passes_its_share(scene_dir, tmp_path, capsys):
    out = tmp_path / "w.usdc"
    assert main(["deform", str(scene_dir / "arm.usda"), "-o", str(out), "--dynamics", "--set", "lag_warning=0.01",
                 "--device", "cpu"]) == 0
    printed = capsys.readouterr()
    assert "dynamics /Arm/Body: largest lag behind the input" in printed.out  # a result: stdout
    assert "warning: /Arm/Body lags more than lag_warning = 1.00% of the diagonal" in printed.err
    assert main(["deform", str(scene_dir / "arm.usda"), "-o", str(out), "--dynamics", "--device", "cpu"]) == 0
    assert "lags more than" not in capsys.readouterr().err



@pytest.mark.parametrize("dynamics", [False, True])
def test_a_frame_that_keeps_the_previous_displacement_stays_out_of_the_colliders(tmp_path, monkeypatch, dynamics):
    """Every solve reported as rolled back (so every frame after the first carries the previous
    displacement) while a sphere sweeps its radius every frame across the belly: the carried
    displacement, taken where the sphere was, would put the skin inside it; the carried result is
    resolved against the colliders like an iteration."""
    import dataclasses

    import pyramid_warp as pw

    real_stats = pw.Deformer.stats.fget
    monkeypatch.setattr(pw.Deformer, "stats", property(lambda self: dataclasses.replace(real_stats(self), rollbacks=1)))
    scene, stage = sweeping_belly(tmp_path)
    pusher = stage.GetPrimAtPath("/Belly/Pusher")
    radius = UsdGeom.Sphere(pusher).GetRadiusAttr().Get()
    thickness = pusher.GetAttribute("pyramid:thickness").Get()
    report = deform(DeformOptions(input=scene, output=tmp_path / "c.usdc", device="cpu",
                                  settings={"dynamics": dynamics, "preroll_frames": 0}))
    rows = [row["meshes"]["/Belly/Skin"] for row in report["per_frame"]]
    assert all(r["fallback"] == "kept the previous frame's displacement" for r in rows[1:])
    preview = Usd.Stage.Open(report["preview"])
    for t in range(1, 13):
        centre = np.array(UsdGeom.Xformable(pusher).ComputeLocalToWorldTransform(t).ExtractTranslation())
        distance = np.linalg.norm(composed_world_points(preview, "/Belly/Skin", t) - centre, axis=1)
        assert distance.min() >= radius + 0.99 * thickness, t


def test_a_converged_frame_the_jiggle_stretches_is_named_so_not_unsettled(tmp_path):
    """The Elephant's monochord vibrator shakes faster than a 3 Hz jiggle follows: its converged frames
    stretch it (edge strain 6 % on a rigid input).  The warning says so and what stiffens it, and the
    frames are not reported as unsettled (more iterations would not change them); at 8 Hz it holds."""
    vibrator = "/SoC_ElephantWithMonochord/Object/Elefant_Monochord_Play/Monochord_Vibrator"

    def run(**settings):
        report = deform(DeformOptions(input=asset("SoC-ElephantWithMonochord.usdc"), output=tmp_path / "v.usdc",
                                      meshes=(vibrator,), frames="1:18", device="cpu",
                                      settings={"dynamics": True, "dynamics_substeps": 2, **settings}))
        return report, [w for row in report["per_frame"] for w in row.get("warnings", [])]

    report, warnings = run(jiggle_frequency=3.0)
    rows = [row["meshes"][vibrator] for row in report["per_frame"]]
    stretched = [r for r in rows if r["strain_rms"] > 0.05]
    assert stretched and all(r["residual"] <= 1e-3 and not r["rollbacks"] for r in stretched)
    assert len(warnings) == len(stretched)
    assert all("the jiggle stretches the skin" in w and "jiggle_frequency" in w for w in warnings)
    assert not report["summary"]["unsettled"]
    _, stiffer = run(jiggle_frequency=8.0)
    assert not stiffer
