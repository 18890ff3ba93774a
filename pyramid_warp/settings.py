"""Solver settings: every knob of the deformer, with its documented default."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from pathlib import Path

from .core.topology import NON_MANIFOLD_POLICIES
from .errors import InputError

SOLVERS = ("jacobi", "chebyshev")
#: Where a deform run authors USD (DeformOptions.authoring, --authoring): "auto" (a writer process on
#: CUDA, a thread on the CPU), or one of the three; app/background_writer.py says what each costs.
AUTHORING_MODES = ("auto", "inline", "thread", "process")
# Far beyond any useful count (defaults are tens), and small enough for the per-iteration history.
MAX_ITERATIONS = 100_000
HEIGHT_MODES = ("auto", "absolute", "scale_safe")
PRECISIONS = ("float32", "float64")


@dataclass(frozen=True)
class SolverConfig:
    """All settings of one skin, immutable once built (a solver sized from them cannot be changed
    under it; derive a new one with :meth:`replace`).  Every field can also be set from USD
    (``pyramid:<camelCaseField>`` on the skin prim), a TOML file or the command line; see README.md
    "Solver settings".

    Iteration control
        iterations: maximum local/global iterations per solve (0 returns the input unchanged).
        tolerance: stop once the residual (RMS of the un-accelerated update, divided by the input's
            bounding-box diagonal) falls to this value; 0 disables the test.
        accuracy: stop once the solver's own estimate of the result's RMS distance from the
            converged solve (``SolveStats.remaining_estimate``), as a share of the input's
            bounding-box diagonal, falls to this value, with ``iterations`` as the cap; 0 disables
            it.  The residual understates that distance a hundredfold or more on soft skins (their
            slow mode is the skin sliding against its attraction), so this, not ``tolerance``, is
            the stop that says how close a frame is (docs/presets.md).
        solver: ``"jacobi"`` (plain iterations) or ``"chebyshev"`` (Wang 2015 semi-iterative
            acceleration on top of the same sweep).

    Chebyshev
        rho: spectral-radius estimate of the plain iteration, in (0, 1); 0 estimates it automatically
            by a probe run (power iteration on the linearised sweep) the first time a weight set is
            solved, then lowered onto a ladder of values (1 - rho in steps of 2**(1/4)), so that
            CPU and CUDA, whose round-off differs, pick the same rho.
        rho_margin: subtracted from an automatic estimate (erring low is safe, erring high rings).
        chebyshev_delay: iterations S run unaccelerated before the omega recurrence starts.
        gamma: under-relaxation of the sweep inside the Chebyshev update (1 = none).

    Safeguard (device-side, no host synchronisation)
        check_interval: iterations between residual checks and checkpoints; 0 disables the
            safeguard, the residual history and the tolerance test.
        divergence_ratio: a residual above ``divergence_ratio`` times the checkpoint's (the lowest
            seen), or a non-finite residual or energy, rolls the iterate back to the checkpoint,
            restarts Chebyshev and widens 1 - rho tenfold (or shortens the step once
            unaccelerated).  Short of such a rise, Chebyshev is read on the residual's envelope:
            it is also rolled back when no check has improved on the checkpoint for 64 iterations
            (diverging, or stalled).  Unaccelerated sweeps use at least 10 and only the rise.  With
            edge strain a residual rises a few fold for some iterations as constraints switch on,
            then decays: that is not divergence, so the ratio must stay above such rises.

    Pyramid coordinates
        height_mode: ``"auto"`` (default: absolute heights unless a bind-time bend probe shows
            they collapse the mesh, then scale-safe; see ``height_probe.py``), ``"absolute"``
            (signed height, StretchMesh's default; rigid invariant; collapses coarse tubes such as
            RiggedSimple's arm once they bend) or ``"scale_safe"`` (per-edge slopes; invariant under
            similarity transforms, for rigs that scale; stretches fine meshes more).
        pyramid_weight: weight of the pyramid-coordinate constraint.
        degenerate_tolerance: relative tolerance (to the local edge length) under which a vertex's
            ring counts as degenerate at bind time; such vertices are frozen to follow the input.
        stability_probe: at bind, run the pure pyramid iteration from the rest pose plus a tiny
            perturbation and freeze the vertices where it grows (extrapolating concave fans, steep
            spikes): the StretchMesh iteration is not a contraction on every real mesh.
        weld_tolerance: vertices closer than this fraction of the rest bounding-box diagonal are
            welded for the solve (split UV/normal seams); 0 welds nothing.
        non_manifold: ``"error"`` rejects non-manifold meshes naming the vertices and edges;
            ``"freeze"`` lets the vertices at non-manifold edges and bow-tie vertices follow the
            input (reported with the frozen vertices).

    Art-directable constraints (each a weight multiplied by an optional painted per-vertex map)
        attract_weight: closeness to the animated input.
        stiffness: StretchMesh stiffness, per-vertex damping toward the current position in [0, 1]
            (1 freezes the vertex at its input).
        edge_strain_weight: edge-strain constraint (ShapeOp EdgeStrain) weight; > 0 makes the global
            step a Jacobi sweep of the coupled system.
        edge_strain_min, edge_strain_max: allowed stretch range, as fractions of the rest length.
        bending_weight: bending constraint weight, 0 = off: the bend angle of every interior edge
            is kept between its rest angle and the input's (the skin bends as far as its input at
            a joint, never further); per hinge it is scaled by how fast the hinge's angle turns
            relative to the mesh's median hinge (at most 30x), so thin strips keep their shape.
        volume_weight: weight of global volume preservation, 0 = off; applied to closed meshes
            only (a mesh with an open boundary encloses no volume).

    The defaults (also the ``"production"`` preset) were chosen on the four usd-wg characters
    (benchmarks/RESULTS.md): edge strain 4 within 0.95-1.05 halves LBS's strain where it strains the
    skin, bending 0.7 keeps the bend angles no further from rest than LBS's (without it the edge
    and pyramid terms crease RiggedFigure's thin shoulder strips to twice LBS's change), volume 1
    keeps the volume within 1% of rest; the cost per frame against the pyramid and attraction terms
    alone is in README.md "Skin quality" (benchmarks/bench_defaults.py).

    Dynamics (jiggle about the animated input; see README.md "Dynamics")
        dynamics: successive frames are backward-Euler time steps (Projective Dynamics) with the
            pyramid constraint as the shape term.
        jiggle_frequency: Hz of the jiggle about the input (times the painted jiggleFrequency
            map); the attraction is m (2 pi f)^2.
        jiggle_damping: damping ratio zeta of the jiggle (times the painted jiggleDamping map);
            0 rings, 1 is critical, above 1 creeps back.  The damping is 2 zeta m (2 pi f).
        follow: where no follow map is painted: 1 follows the animation exactly, 0 jiggles
            freely, values between blend the output.
        mass: per-vertex mass (times the painted mass map), relative to pyramid_weight: the shape
            term's own frequency is sqrt(pyramid_weight / mass) / (2 pi).
        density: > 0 makes masses lumped: mass x density x painted density map x vertex area.
        substeps: solves per frame (the input is interpolated linearly between frames).
        preroll_frames: steps on the first frame's pose before it is written, settling the skin.
        time_step: seconds per frame; 0 takes it from the stage (stride / timeCodesPerSecond).
        gravity: acceleration in scene units per second squared, along -up.
        lag_warning: warn when the output is further than this share of the input's bounding-box
            diagonal from the input.

    Collisions
        collision_substeps: steps of pass 1 per frame, per dynamics substep with dynamics (the
            collider is interpolated between its two poses at each step).

    Numerics and device
        precision: ``"float32"`` or ``"float64"`` (the same kernels, reference runs).
        cuda_graph: capture the iteration loop in a CUDA graph on CUDA devices.
    """

    iterations: int = 20
    tolerance: float = 0.0
    accuracy: float = 0.0
    solver: str = "chebyshev"

    rho: float = 0.0
    rho_margin: float = 0.002
    chebyshev_delay: int = 5
    gamma: float = 1.0

    check_interval: int = 8
    divergence_ratio: float = 10.0

    height_mode: str = "auto"
    pyramid_weight: float = 1.0
    degenerate_tolerance: float = 1e-6
    weld_tolerance: float = 1e-7
    non_manifold: str = "error"
    stability_probe: bool = True

    attract_weight: float = 0.1
    stiffness: float = 0.0
    edge_strain_weight: float = 4.0
    edge_strain_min: float = 0.95
    edge_strain_max: float = 1.05
    bending_weight: float = 0.7
    volume_weight: float = 1.0

    dynamics: bool = False
    jiggle_frequency: float = 4.0
    jiggle_damping: float = 0.5
    follow: float = 0.0
    mass: float = 1e-3
    density: float = 0.0
    substeps: int = 1
    preroll_frames: int = 12
    time_step: float = 0.0
    gravity: float = 0.0
    lag_warning: float = 0.05

    collision_substeps: int = 4

    precision: str = "float32"
    cuda_graph: bool = True

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose value is out of range."""

        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"SolverConfig.{name} = {getattr(self, name)!r}: {what}")

        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float):
                need(math.isfinite(value), f.name, "must be finite")
        need(int(self.iterations) == self.iterations and 0 <= self.iterations <= MAX_ITERATIONS, "iterations",
             f"must be an integer from 0 to {MAX_ITERATIONS}")
        need(self.tolerance >= 0.0, "tolerance", "must be >= 0")
        need(0.0 <= self.accuracy < 1.0, "accuracy", "must be in [0, 1) (a share of the diagonal; 0 = off)")
        need(self.solver in SOLVERS, "solver", f"must be one of {SOLVERS}")
        need(0.0 <= self.rho < 1.0, "rho", "must be in [0, 1) (0 = estimate automatically)")
        need(0.0 <= self.rho_margin < 1.0, "rho_margin", "must be in [0, 1)")
        need(self.chebyshev_delay >= 0, "chebyshev_delay", "must be >= 0")
        need(0.0 < self.gamma <= 2.0, "gamma", "must be in (0, 2]")
        need(self.check_interval >= 0, "check_interval", "must be >= 0")
        need(self.divergence_ratio >= 1.0, "divergence_ratio", "must be >= 1")
        need(self.height_mode in HEIGHT_MODES, "height_mode", f"must be one of {HEIGHT_MODES}")
        need(self.pyramid_weight >= 0.0, "pyramid_weight", "must be >= 0")
        need(0.0 < self.degenerate_tolerance < 1.0, "degenerate_tolerance", "must be in (0, 1)")
        need(0.0 <= self.weld_tolerance < 1e-2, "weld_tolerance", "must be in [0, 0.01)")
        need(self.non_manifold in NON_MANIFOLD_POLICIES, "non_manifold", f"must be one of {NON_MANIFOLD_POLICIES}")
        need(self.attract_weight >= 0.0, "attract_weight", "must be >= 0")
        need(0.0 <= self.stiffness <= 1.0, "stiffness", "must be in [0, 1]")
        need(self.edge_strain_weight >= 0.0, "edge_strain_weight", "must be >= 0")
        need(0.0 < self.edge_strain_min <= 1.0 <= self.edge_strain_max, "edge_strain_min",
             "need 0 < edge_strain_min <= 1 <= edge_strain_max")
        need(self.bending_weight >= 0.0, "bending_weight", "must be >= 0")
        need(self.volume_weight >= 0.0, "volume_weight", "must be >= 0")
        need(self.mass > 0.0, "mass", "must be > 0")
        need(self.time_step >= 0.0, "time_step", "must be >= 0 (0 = from the stage frame rate)")
        need(int(self.collision_substeps) == self.collision_substeps and self.collision_substeps >= 1,
             "collision_substeps", "must be an integer >= 1")
        need(self.jiggle_frequency > 0.0, "jiggle_frequency", "must be > 0 (Hz)")
        need(self.jiggle_damping >= 0.0, "jiggle_damping", "must be >= 0 (a damping ratio)")
        need(0.0 <= self.follow <= 1.0, "follow", "must be in [0, 1]")
        need(self.density >= 0.0, "density", "must be >= 0 (0 = uniform masses)")
        need(int(self.substeps) == self.substeps and self.substeps >= 1, "substeps", "must be an integer >= 1")
        need(int(self.preroll_frames) == self.preroll_frames and self.preroll_frames >= 0, "preroll_frames",
             "must be an integer >= 0")
        need(self.lag_warning > 0.0, "lag_warning", "must be > 0")
        need(self.precision in PRECISIONS, "precision", f"must be one of {PRECISIONS}")

    @classmethod
    def preset(cls, name: str, **changes) -> "SolverConfig":
        """The settings of preset ``name`` (see :data:`PRESETS`), with ``changes`` applied."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
        return cls(**{**PRESETS[name], **changes})

    def replace(self, **changes) -> "SolverConfig":
        """A copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_mapping(cls, values: dict, source: str = "settings") -> "SolverConfig":
        """Build from a name -> value mapping (TOML table, USD attributes), converting types and
        rejecting unknown names with a message that names ``source``."""
        known = {f.name: f for f in fields(cls)}
        kwargs = {}
        for name, value in values.items():
            if name not in known:
                raise ValueError(f"{source}: unknown solver setting {name!r}; known: {', '.join(known)}")
            kwargs[name] = _coerce(known[name], value, source)
        return cls(**kwargs)

    def updated(self, values: dict, source: str = "settings") -> "SolverConfig":
        """A copy with the name -> value mapping applied (same checks as :meth:`from_mapping`)."""
        merged = dataclasses.asdict(self)
        merged.update(values)
        return SolverConfig.from_mapping(merged, source)


#: Named settings.  ``production`` is the defaults (measured to beat LBS on the usd-wg characters);
#: ``preview`` drops the coupled edge-strain, bending and volume terms and halves the iterations
#: for fast looks at a shot (strain and volume as without them: benchmarks/RESULTS.md);
#: ``reference`` is a converged float64 result (float32 cannot resolve below its round-off).
#: Each one's measured error and speed: docs/presets.md.
PRESETS = {
    "production": {},
    "preview": {"iterations": 10, "edge_strain_weight": 0.0, "bending_weight": 0.0, "volume_weight": 0.0},
    "reference": {"precision": "float64", "accuracy": 1e-6, "iterations": 20_000},
}


def _coerce(f: dataclasses.Field, value, source: str):
    kind = type(f.default)
    try:
        if kind is bool:
            if isinstance(value, str):
                lowered = value.strip().lower()
                if lowered in ("1", "true", "yes", "on"):
                    return True
                if lowered in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if kind is int:
            as_float = float(value)
            if as_float != int(as_float):
                raise ValueError(value)
            return int(as_float)
        if kind is float:
            return float(value)
        return str(value)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: solver setting {f.name!r} expects {kind.__name__}, got {value!r}") from None


OUTPUT_SUFFIXES = (".usd", ".usdc", ".usda")
SOLVE_WEIGHTS = ("attract", "stiffness", "edge_strain", "mass", "pinned", "follow", "frequency", "damping", "density")
UP_VECTORS = {"Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


def load_config_file(path: Path | None) -> tuple[dict, dict]:
    """A TOML file of SolverConfig fields, with optional ``[mesh."/prim/path"]`` tables.

    Returns (settings for every mesh, prim path -> settings for that mesh)."""
    if path is None:
        return {}, {}
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib
    path = Path(path)
    try:
        with open(path, "rb") as stream:
            table = tomllib.load(stream)
    except FileNotFoundError:
        raise InputError(f"--config {path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--config {path}: not valid TOML: {exc}") from None
    per_mesh = table.pop("mesh", {})
    if not isinstance(per_mesh, dict) or not all(isinstance(v, dict) for v in per_mesh.values()):
        raise InputError(f'--config {path}: "mesh" must hold tables like [mesh."/Char/Body"]')
    return table, per_mesh


def skin_config(prim_settings: dict, file_settings: dict, mesh_settings: dict, cli_settings: dict,
                prim_path: str, config_path: Path | None, preset: str | None = None) -> SolverConfig:
    """The preset < ``pyramid:*`` attributes on the prim < the TOML file < its mesh table < flags
    (:func:`skin_settings` without the preset's name)."""
    return skin_settings(prim_settings, file_settings, mesh_settings, cli_settings, prim_path, config_path, preset)[0]


def skin_settings(prim_settings: dict, file_settings: dict, mesh_settings: dict, cli_settings: dict,
                  prim_path: str, config_path: Path | None, preset: str | None = None) -> tuple[SolverConfig, str]:
    """One skin's settings and the name of the preset they start from.

    The preset is the one named last of: the prim's ``pyramid:preset`` (``prim_settings["preset"]``),
    the TOML file's ``preset``, its mesh table's ``preset``, ``--preset`` (``preset``); ``production``
    (the defaults) when none is.  Over it, as for every setting: the prim's ``pyramid:*`` attributes
    < the TOML file < its mesh table < flags."""
    layers = [(dict(prim_settings), f"prim {prim_path} pyramid:preset"), (dict(file_settings), f"--config {config_path}"),
              (dict(mesh_settings), f'--config {config_path} [mesh."{prim_path}"]')]
    chosen, chosen_source = "production", None
    for values, source in layers:
        if "preset" in values:
            chosen, chosen_source = values.pop("preset"), source
    if preset is not None:
        chosen, chosen_source = preset, "--preset"
    if chosen not in PRESETS:
        where = f"{chosen_source}: " if chosen_source else ""
        raise InputError(f"{where}unknown preset {chosen!r}; presets: {', '.join(PRESETS)}")
    (prim_settings, _), (file_settings, _), (mesh_settings, _) = layers
    config = SolverConfig.from_mapping({**PRESETS[chosen], **prim_settings}, source=f"prim {prim_path}")
    if file_settings:
        config = config.updated(file_settings, source=f"--config {config_path}")
    if mesh_settings:
        config = config.updated(mesh_settings, source=f'--config {config_path} [mesh."{prim_path}"]')
    if cli_settings:
        config = config.updated(cli_settings, source="command line")
    return config, chosen


def preset_overrides(config: SolverConfig, preset: str) -> dict:
    """The settings of ``config`` that differ from preset ``preset``'s (what the report lists beside
    the preset's name)."""
    base = dataclasses.asdict(SolverConfig.preset(preset))
    return {name: value for name, value in dataclasses.asdict(config).items() if base[name] != value}
