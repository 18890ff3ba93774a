"""One ``SkinJob`` per deformed mesh: its Deformer, painted maps and (only when colliders are
selected) its CollisionPipeline."""

from __future__ import annotations

import numpy as np
import warp as wp
from pxr import Usd

from ..errors import InputError
from ..settings import SOLVE_WEIGHTS, UP_VECTORS, SolverConfig
from ..usd.reader import SkinSource
from ..usd.writer import MeshOutput


class SkinJob:
    """A skin being deformed: its Deformer, painted maps, collisions and per-frame statistics."""

    def __init__(self, skin: SkinSource, config: SolverConfig, rest: np.ndarray, rest_source: str,
                 weights: dict, device: str, time_step: float, up_axis: str = "Y"):
        import pyramid_warp as pw

        self.skin = skin
        self.config = config
        self.rest_source = rest_source
        self.weights = weights
        self.time_step = time_step
        self.output = MeshOutput.for_skin(skin)
        self.collisions = None
        self.collision_weight = None
        self.previous_output = None
        self.previous_time = None
        try:
            self.deformer = pw.Deformer(rest, skin.face_vertex_counts, skin.face_vertex_indices, config=config,
                                        device=device, up_axis=UP_VECTORS[up_axis])
        except ValueError as exc:
            raise InputError(f"prim {skin.path}: {exc}") from None
        self._solve_weights = {k: weights[k] for k in SOLVE_WEIGHTS if k in weights}

    def attach_colliders(self, stage: Usd.Stage, collider_paths: list[str], device: str) -> None:
        # Imported here so that a stage without colliders never needs the collision module.
        from ..collision.pipeline import CollisionPipeline
        from ..usd.colliders import read_colliders

        # Collisions act on the solver's (welded) vertices, like the solve they feed.
        self.collisions = CollisionPipeline(read_colliders(stage, collider_paths),
                                            num_skin_points=self.deformer.num_solver_points,
                                            device=device, substeps=self.config.collision_substeps)
        if "collision_weight" in self.weights:
            welded_weight = self.deformer.to_solver(self.weights["collision_weight"])
            self.collision_weight = wp.array(welded_weight.astype(np.float32), dtype=wp.float32, device=device)

    def solve(self, t: float, target: wp.array) -> tuple[np.ndarray, dict]:
        """Deform frame ``t`` from its world-space input ``target``; returns (world points, stats)."""
        contacts = None
        solve_input = target
        if self.collisions is not None:
            self.collisions.begin_frame(self.previous_time, t)
            welded_target = target
            if not self.deformer.welding.is_identity:
                welded_target = wp.array(self.deformer.to_solver(target.numpy()), dtype=wp.vec3, device=target.device)
            solve_input = self.collisions.resolve_input(self.previous_output, welded_target,
                                                        collision_weight=self.collision_weight)
            contacts = self.collisions
        try:
            out = self.deformer.solve(solve_input, contacts=contacts, time_step=self.time_step,
                                      welded=self.collisions is not None, **self._solve_weights)
        except ValueError as exc:
            raise InputError(f"prim {self.skin.path}, frame {t:g}: {exc}") from None
        stats = self.deformer.stats
        row = {
            "iterations": int(stats.iterations),
            # None (null in JSON) where nothing was measured: no iteration ran or checks are off.
            "residual": stats.final_residual if np.isfinite(stats.final_residual) else None,
            "solve_ms": float(stats.solve_ms),
            "converged": bool(stats.converged),
            "rollbacks": int(stats.rollbacks),
            "frozen_vertices": int(np.asarray(stats.frozen_vertices).size),
        }
        if self.collisions is not None:
            row["collisions"] = {k: (float(v) if k == "max_penetration" else int(v))
                                 for k, v in self.collisions.frame_report().items()}
            self.previous_output = wp.array(out, dtype=wp.vec3, device=target.device)
            out = self.deformer.from_solver(out)
        self.previous_time = t
        return out, row

    def frame_warnings(self, row: dict) -> list[str]:
        warnings = []
        if row["rollbacks"]:
            warnings.append(f"{self.skin.path}: the safeguard rolled back {row['rollbacks']} time(s)")
        if self.config.tolerance > 0.0 and not row["converged"]:
            warnings.append(f"{self.skin.path}: not converged after {row['iterations']} iterations")
        pinched = row.get("collisions", {}).get("pinched", 0)
        if pinched:
            warnings.append(f"{self.skin.path}: {pinched} pinched vertex(es) resolved softly")
        return warnings
