"""What the automatic choices save: the solve of each usd-wg character with the choices pyramid_warp
makes for it, against the same solve with each choice forced the expensive way, side by side
(interleaved frame by frame, so that load on a shared machine hits every variant alike).

    python benchmarks/bench_auto_choices.py [--device cpu] [--characters CesiumMan ...] [--frames 6]
                                            [--repeats 3] [--json FILE]

The choices, and how each is forced through public settings:

* height mode: ``height_mode = "auto"`` binds with absolute heights unless a bend probe shows they
  collapse the mesh.  Forced: the other mode (``height_mode`` set to it).
* no collider, no collision kernels: a skin without colliders runs neither pass.  Forced: the same
  solve with a ``CollisionPipeline`` against one closed mesh collider (an icosphere, 0.1 of the
  skin's diagonal across) ten diagonals away, so that both passes run and find nothing
  (``pw.deform_stage`` does the same for a stage with such a collider prim).
* no coupled sweep for the pyramid and attraction terms alone: with no edge-strain weight each
  vertex's global step is a direct assignment; any edge-strain weight makes it a Jacobi sweep of
  the coupled system.  Measured on the terms alone (``edge_strain_weight``, ``bending_weight`` and
  ``volume_weight`` 0, the ``preview`` preset's terms); forced: ``edge_strain_weight = 1e-6``, a
  weight too small to change the result.
* volume off on an open mesh: the solver drops the volume term where the mesh has a boundary
  (an open mesh encloses no volume), and no setting turns it back on there: this choice cannot be
  forced through public settings, so it is reported, not timed.

Each variant is one :class:`pyramid_warp.Deformer` (the production defaults unless said) solving
``--frames`` frames spread over the character's animation, each frame's wall time from its input
on the device to its result back on the host (collision pass 1 included where it runs), after a
first solve that compiles and probes.  Prints a Markdown table of the median ms per frame and each
variant's bind time (where ``auto`` runs its height probe); ``--json`` writes every figure.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # set before the kernels' import starts Warp

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import characters  # noqa: E402
import pyramid_warp as pw  # noqa: E402
from pyramid_warp.collision import CollisionPipeline, MeshCollider  # noqa: E402

#: The terms-alone solve (the ``preview`` preset's terms at the production iterations).
TERMS_ALONE = {"edge_strain_weight": 0.0, "bending_weight": 0.0, "volume_weight": 0.0}
#: An edge-strain weight that switches the coupled sweep on without changing the result.
TINY_EDGE_WEIGHT = 1e-6
OTHER_HEIGHT_MODE = {"absolute": "scale_safe", "scale_safe": "absolute"}


class Variant:
    """One deformer and how it solves a frame: ``step(input)`` with the input on the device, the
    result back on the host when it returns."""

    def __init__(self, mesh: characters.SkinnedMesh, device: str, settings: dict, far_collider: bool = False):
        self.deformer = pw.Deformer(mesh.rest, mesh.counts, mesh.indices, config=pw.SolverConfig(**settings),
                                    device=device)
        n = self.deformer.num_solver_points
        vec3 = self.deformer.model.vec3
        self.out = wp.empty(n if far_collider else len(mesh.rest), dtype=vec3, device=device)
        self.collisions = None
        if far_collider:
            self.collisions = CollisionPipeline([far_mesh_collider(mesh.rest)], num_skin_points=n, device=device,
                                                substeps=self.deformer.config.collision_substeps)
            self.welded = wp.empty(n, dtype=wp.vec3, device=device)
            self.history = wp.empty(n, dtype=vec3, device=device)
            self.time = None
        self.ms: list[float] = []

    def step(self, frame: wp.array) -> None:
        began = time.perf_counter()
        if self.collisions is None:
            self.deformer.solve(frame, out=self.out)
        else:
            # What the frame loop does for a skin with colliders (app/job.py): weld, pass 1 from the
            # previous result, then the solve with pass 2 after every iteration.
            t = 0.0 if self.time is None else self.time + 1.0
            self.collisions.begin_frame(self.time, t)
            self.deformer.weld_on_device(frame, self.welded)
            resolved = self.collisions.resolve_input(None if self.time is None else self.history, self.welded)
            self.deformer.solve(resolved, contacts=self.collisions, welded=True, out=self.out)
            wp.copy(self.history, self.out)
            self.time = t
        self.out.numpy()
        self.deformer.stats  # noqa: B018 - reading the stats waits for the solve and checks its input
        self.ms.append(1e3 * (time.perf_counter() - began))


def far_mesh_collider(rest: np.ndarray) -> MeshCollider:
    """A closed icosphere 0.1 of the skin's diagonal across, ten diagonals beyond its bounding box."""
    import trimesh

    low, high = rest.min(axis=0), rest.max(axis=0)
    diagonal = float(np.linalg.norm(high - low))
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05 * diagonal)
    return MeshCollider(np.asarray(sphere.faces), np.asarray(sphere.vertices) + high + 10.0 * diagonal, name="far")


def measure(mesh: characters.SkinnedMesh, device: str, frames: int, repeats: int) -> dict:
    """The character's variants, solved interleaved frame by frame: the median ms per frame of each."""
    automatic = Variant(mesh, device, {})
    chosen = automatic.deformer.height_mode
    variants = {
        "automatic": automatic,
        "other height mode": Variant(mesh, device, {"height_mode": OTHER_HEIGHT_MODE[chosen]}),
        "far collider": Variant(mesh, device, {}, far_collider=True),
        "terms alone": Variant(mesh, device, TERMS_ALONE),
        "terms alone, coupled sweep": Variant(mesh, device, {**TERMS_ALONE, "edge_strain_weight": TINY_EDGE_WEIGHT}),
    }
    picks = np.linspace(0, len(mesh.frames) - 1, frames + 1).round().astype(int)
    inputs = [wp.array(mesh.frames[i].astype(np.float32), dtype=wp.vec3, device=device) for i in picks]
    for variant in variants.values():
        variant.step(inputs[0])  # compile, probe rho, capture graphs
        variant.ms.clear()
    for _ in range(repeats):
        for frame in inputs[1:]:
            for variant in variants.values():
                variant.step(frame)
    open_mesh = bool(automatic.deformer.model.topology.is_boundary.any())
    return {
        "character": mesh.character, "mesh": mesh.path, "points": len(mesh.rest), "frames": frames,
        "repeats": repeats, "device": device, "device_name": wp.get_device(device).name,
        "height_mode": chosen, "other_height_mode": OTHER_HEIGHT_MODE[chosen], "open": open_mesh,
        "volume": "off (open mesh; cannot be forced on)" if open_mesh else "on (closed mesh)",
        "ms": {name: float(np.median(v.ms)) for name, v in variants.items()},
        # The bind's wall time: "auto" pays for the height probe there, a forced mode does not.
        "bind_s": {name: float(sum(v.deformer.bind_seconds.values())) for name, v in variants.items()},
    }


def markdown_table(rows: list[dict]) -> str:
    lines = ["| character (points) | automatic ms | height mode: chosen / other ms | bind s: auto / other mode "
             "| far collider ms | terms alone ms / coupled sweep forced ms | volume term |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        ms = r["ms"]
        base, alone = ms["automatic"], ms["terms alone"]
        lines.append(
            f"| {r['character']} ({r['points']}) | {base:.2f} | {r['height_mode']} / {r['other_height_mode']} "
            f"{ms['other height mode']:.2f} ({ms['other height mode'] / base:.2f}x) "
            f"| {r['bind_s']['automatic']:.2f} / {r['bind_s']['other height mode']:.2f} "
            f"| {ms['far collider']:.2f} ({ms['far collider'] / base:.2f}x) "
            f"| {alone:.2f} / {ms['terms alone, coupled sweep']:.2f} ({ms['terms alone, coupled sweep'] / alone:.2f}x) "
            f"| {r['volume']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--characters", nargs="*", default=list(characters.CHARACTERS))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--frames", type=int, default=6, help="frames per character, spread over its animation")
    parser.add_argument("--repeats", type=int, default=3, help="times every frame is solved by every variant")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--cache", type=Path, default=Path(__file__).resolve().parent / ".cache")
    args = parser.parse_args(argv)
    rows = []
    for character in args.characters:
        # The character's largest skinned mesh (the Elephant's body, not its monochord's string).
        mesh = max(characters.load_character(character, cache=args.cache), key=lambda m: len(m.rest))
        rows.append(measure(mesh, str(wp.get_device(args.device)), args.frames, args.repeats))
        print(json.dumps(rows[-1]), file=sys.stderr)
    print(markdown_table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
