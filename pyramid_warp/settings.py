"""Solver settings: every knob of the deformer, with its documented default."""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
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
#: Settings that were renamed, old name -> new.  An old name stops with the new one: it is not kept
#: as a second spelling (``substeps`` read as collision steps on the command line, dynamics steps in
#: --set).
RENAMED_SETTINGS = {"substeps": "dynamics_substeps"}
#: The namespace of settings on a prim: ``pyramid:<camelCase name>``.
USD_SETTING_PREFIX = "pyramid:"


def camel_case(snake: str) -> str:
    """``attract_weight`` -> ``attractWeight``: the USD spelling of a Python/TOML name."""
    head, *rest = snake.split("_")
    return head + "".join(word[:1].upper() + word[1:] for word in rest)


def snake_case(camel: str) -> str:
    """``attractWeight`` -> ``attract_weight``: the Python/TOML name of a USD spelling."""
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", camel).lower()


def usd_setting_name(name: str) -> str:
    """``attract_weight`` -> ``pyramid:attractWeight``, the attribute on the skin prim."""
    return USD_SETTING_PREFIX + camel_case(name)


class SettingError(ValueError):
    """A setting's value out of range: which field, its value and the rule (:meth:`SolverConfig.validate`)."""

    def __init__(self, field: str, value, reason: str):
        super().__init__(f"SolverConfig.{field} = {value!r}: {reason}")
        self.field, self.value, self.reason = field, value, reason


@dataclass(frozen=True)
class Allowed:
    """The values a setting accepts: a closed or open interval (whole numbers only when
    ``integer``), one of ``choices``, or true and false (``boolean``)."""

    lower: float = -math.inf
    upper: float = math.inf
    lower_open: bool = False
    upper_open: bool = False
    integer: bool = False
    choices: tuple[str, ...] = ()
    boolean: bool = False

    def accepts(self, value) -> bool:
        if self.boolean:
            return value in (True, False)
        if self.choices:
            return value in self.choices
        if self.integer and int(value) != value:
            return False
        above = value > self.lower if self.lower_open else value >= self.lower
        below = value < self.upper if self.upper_open else value <= self.upper
        return above and below

    def rule(self) -> str:
        """What the setting accepts, as the error message and the settings reference say it."""
        if self.boolean:
            return "true or false"
        if self.choices:
            return "one of " + ", ".join(f"'{c}'" for c in self.choices)
        low, high = math.isfinite(self.lower), math.isfinite(self.upper)
        if self.integer:
            if low and high:
                return f"an integer from {self.lower:g} to {self.upper:g}"
            return f"an integer {'>' if self.lower_open else '>='} {self.lower:g}" if low else "an integer"
        if low and high:
            return (f"in {'(' if self.lower_open else '['}{self.lower:g}, {self.upper:g}"
                    f"{')' if self.upper_open else ']'}")
        if low:
            return f"{'>' if self.lower_open else '>='} {self.lower:g}"
        if high:
            return f"{'<' if self.upper_open else '<='} {self.upper:g}"
        return "finite"


@dataclass(frozen=True)
class SettingDoc:
    """What one setting means, in which group the reference lists it, what it accepts and its unit."""

    group: str
    meaning: str
    allowed: Allowed = Allowed()
    unit: str = ""


def _setting(default, group: str, meaning: str, allowed: Allowed = Allowed(), unit: str = ""):
    if isinstance(default, bool):
        allowed = Allowed(boolean=True)
    return dataclasses.field(default=default, metadata={"doc": SettingDoc(group, meaning, allowed, unit)})


_AT_LEAST_0 = Allowed(lower=0.0)
_ABOVE_0 = Allowed(lower=0.0, lower_open=True)
_SHARE = Allowed(lower=0.0, upper=1.0)
_COUNT_FROM_0 = Allowed(lower=0, integer=True)
_COUNT_FROM_1 = Allowed(lower=1, integer=True)
_DIAGONAL = "share of the bounding-box diagonal"


@dataclass(frozen=True)
class SolverConfig:
    """All settings of one skin, immutable once built (a solver sized from them cannot be changed
    under it; derive a new one with :meth:`replace`).  Every field can also be set from USD
    (``pyramid:<camelCaseField>`` on the skin prim), a TOML file or the command line.  Each field's
    meaning, unit and accepted values are stated once, in its metadata (:func:`setting_docs`);
    the reference docs/settings.md is generated from them, and so is the list below."""

    iterations: int = _setting(
        20, "Iteration control", "maximum local/global iterations per solve; 0 returns the input unchanged",
        Allowed(lower=0, upper=MAX_ITERATIONS, integer=True))
    tolerance: float = _setting(
        0.0, "Iteration control",
        "stop at a check once the residual is at or below this; 0 never stops early. The residual is the "
        "RMS, over the free vertices, of the step the un-accelerated sweep would take, divided by the "
        "input's bounding-box diagonal (dimensionless, scale invariant)", _AT_LEAST_0, _DIAGONAL)
    accuracy: float = _setting(
        0.0, "Iteration control",
        "stop at a check once the solver's own estimate of the result's RMS distance from the converged solve "
        "(`SolveStats.remaining_estimate`) is at or below this, with `iterations` as the cap; 0 never stops "
        "early. The residual understates that distance a hundredfold or more on soft skins (their slow mode is "
        "the skin sliding against its attraction), so this, not `tolerance`, says how close a frame is "
        "(docs/presets.md)", Allowed(lower=0.0, upper=1.0, upper_open=True), _DIAGONAL)
    solver: str = _setting(
        "chebyshev", "Iteration control",
        "`jacobi`: plain iterations; `chebyshev`: Wang 2015 semi-iterative acceleration of the same sweep",
        Allowed(choices=SOLVERS))
    coarse_correction: bool = _setting(
        False, "Iteration control",
        "two-level correction: every `coarse_interval` iterations, solve for the smooth slide of regions of "
        "the skin (about 8 vertices each, at most 1024 regions) that the sweep alone removes slowly, from a "
        "coarse operator built once per weight set; 3-5x closer to the converged result at 20 iterations, but "
        "it can settle on another fixed point of the sweep than plain iterations do (docs/presets.md)")
    coarse_interval: int = _setting(
        4, "Iteration control", "iterations between two-level corrections (the first after this many)",
        _COUNT_FROM_1, "iterations")

    rho: float = _setting(
        0.0, "Chebyshev",
        "spectral-radius estimate of the plain sweep; 0 measures it automatically, by a probe run the first "
        "time a weight set is solved", Allowed(lower=0.0, upper=1.0, upper_open=True))
    rho_margin: float = _setting(
        0.002, "Chebyshev", "subtracted from the automatic estimate (erring low is safe, erring high rings)",
        Allowed(lower=0.0, upper=1.0, upper_open=True))
    chebyshev_delay: int = _setting(
        5, "Chebyshev", "iterations run unaccelerated before the omega recurrence starts", _COUNT_FROM_0,
        "iterations")
    gamma: float = _setting(
        1.0, "Chebyshev", "under-relaxation of the sweep inside the Chebyshev update (1 = none)",
        Allowed(lower=0.0, upper=2.0, lower_open=True))

    check_interval: int = _setting(
        8, "Safeguard",
        "iterations between residual checks and checkpoints (also the first and last iteration); 0 disables "
        "the safeguard, the residual history and the tolerance test", _COUNT_FROM_0, "iterations")
    divergence_ratio: float = _setting(
        10.0, "Safeguard",
        "a residual above this multiple of the checkpoint's (the lowest seen), or a non-finite residual or "
        "energy, rolls the iterate back to the checkpoint, restarts Chebyshev and widens 1 - rho tenfold (once "
        "unaccelerated, shortens the step); Chebyshev is also rolled back when no check has improved on the "
        "checkpoint for 64 iterations. Unaccelerated sweeps use at least 10", Allowed(lower=1.0))

    height_mode: str = _setting(
        "auto", "Pyramid coordinates",
        "`absolute`: signed height above the ring plane (StretchMesh's; rigid invariant); `scale_safe`: "
        "per-edge slopes (invariant under similarity transforms, for rigs that scale); `auto`: absolute "
        "heights unless a bend probe at bind shows they collapse the mesh, then scale-safe",
        Allowed(choices=HEIGHT_MODES))
    pyramid_weight: float = _setting(1.0, "Pyramid coordinates", "weight of the pyramid-coordinate constraint",
                                     _AT_LEAST_0)
    degenerate_tolerance: float = _setting(
        1e-6, "Pyramid coordinates",
        "under this, relative to each vertex's mean ring edge length, a ring counts as degenerate at bind "
        "and its vertex follows the input", Allowed(lower=0.0, upper=1.0, lower_open=True, upper_open=True))
    weld_tolerance: float = _setting(
        1e-7, "Pyramid coordinates",
        "rest vertices closer than this are welded for the solve (the split UV/normal seams of exports); "
        "inputs, maps and outputs keep the mesh's vertex order; 0 welds nothing",
        Allowed(lower=0.0, upper=1e-2, upper_open=True), _DIAGONAL)
    non_manifold: str = _setting(
        "error", "Pyramid coordinates",
        "`error`: reject a non-manifold mesh naming the vertices and edges; `freeze`: vertices at "
        "non-manifold edges and bow-tie vertices follow the input", Allowed(choices=NON_MANIFOLD_POLICIES))
    stability_probe: bool = _setting(
        True, "Pyramid coordinates",
        "at bind, run the pure pyramid iteration from the rest pose plus a tiny perturbation and freeze the "
        "vertices where it grows (the iteration is not a contraction on every real mesh)")

    attract_weight: float = _setting(
        0.1, "Constraints", "closeness to the animated input (times the painted `attract` map)", _AT_LEAST_0)
    stiffness: float = _setting(
        0.0, "Constraints",
        "StretchMesh stiffness: per-vertex damping toward the current position; 1 freezes the vertex at its "
        "input (a painted `stiffness` map replaces it)", _SHARE)
    edge_strain_weight: float = _setting(
        4.0, "Constraints",
        "ShapeOp EdgeStrain weight (times the mean of the painted `edge_strain` map at the edge's ends); > 0 "
        "makes the global step a Jacobi sweep of the coupled system", _AT_LEAST_0)
    edge_strain_min: float = _setting(
        0.95, "Constraints", "shortest edge the edge-strain term allows",
        Allowed(lower=0.0, upper=1.0, lower_open=True), "fraction of the rest length")
    edge_strain_max: float = _setting(
        1.05, "Constraints", "longest edge the edge-strain term allows", Allowed(lower=1.0),
        "fraction of the rest length")
    bending_weight: float = _setting(
        0.7, "Constraints",
        "bending weight (0 = off): every interior edge's bend angle is kept between its rest angle and the "
        "input's, so the skin bends as far as its input at a joint and creases no further; per hinge it is "
        "scaled by how fast the hinge's angle turns against the mesh's median hinge (at most 30x)", _AT_LEAST_0)
    volume_weight: float = _setting(
        1.0, "Constraints",
        "weight of global volume preservation, re-measured every iteration (closed meshes only; 0 = off)",
        _AT_LEAST_0)

    dynamics: bool = _setting(
        False, "Dynamics",
        "jiggle about the animated input: successive solves are backward-Euler time steps (Projective "
        "Dynamics) with the pyramid constraint as the shape term")
    jiggle_frequency: float = _setting(
        4.0, "Dynamics",
        "frequency of the jiggle about the input (times the painted `jiggle_frequency` map); the attraction is "
        "m (2 pi f)^2", _ABOVE_0, "Hz")
    jiggle_damping: float = _setting(
        0.5, "Dynamics",
        "damping ratio zeta (times the painted `jiggle_damping` map): 0 rings, 1 is critical, above 1 creeps back; "
        "the damping is 2 zeta m (2 pi f) against the velocity relative to the input", _AT_LEAST_0)
    follow: float = _setting(
        0.0, "Dynamics",
        "where no `follow` map is painted: 1 follows the animation exactly, 0 jiggles freely, between blends",
        _SHARE)
    mass: float = _setting(
        1e-3, "Dynamics",
        "per-vertex mass (times the painted `mass` map), relative to `pyramid_weight`: the shape term's own "
        "frequency is sqrt(pyramid_weight / mass) / (2 pi)", _ABOVE_0)
    density: float = _setting(
        0.0, "Dynamics",
        "> 0: lumped masses, mass x density x painted `density` map x vertex area; 0: uniform masses",
        _AT_LEAST_0)
    dynamics_substeps: int = _setting(
        1, "Dynamics", "dynamic solves per frame (the input is interpolated linearly between frames)",
        _COUNT_FROM_1)
    preroll_frames: int = _setting(
        12, "Dynamics", "steps on the first frame's pose before it is written, settling the skin from rest",
        _COUNT_FROM_0, "steps")
    time_step: float = _setting(
        0.0, "Dynamics", "seconds per frame; 0 takes it from the stage (stride / timeCodesPerSecond)",
        _AT_LEAST_0, "s")
    gravity: float = _setting(
        0.0, "Dynamics", "acceleration along -up (off by default: the animation already carries the weight)",
        unit="scene units / s^2")
    lag_warning: float = _setting(
        0.05, "Dynamics", "warn when the output is further than this from the input", _ABOVE_0, _DIAGONAL)

    collision_substeps: int = _setting(
        4, "Collisions",
        "pass-1 steps per frame (per dynamics substep with dynamics); colliders are interpolated between "
        "their two poses at each step", _COUNT_FROM_1)

    write_velocities: bool = _setting(
        True, "Output",
        "author `velocities` (central differences of the written points) with every frame; off, none are "
        "written and the input's own are blocked (motion blur then reads the change of the points between "
        "samples): half the bytes to author and store")

    precision: str = _setting(
        "float32", "Numerics and device", "the solver's float type (the same generic kernels; float64 for "
        "reference runs)", Allowed(choices=PRECISIONS))
    cuda_graph: bool = _setting(
        True, "Numerics and device", "capture the iteration loop in a CUDA graph on CUDA devices (replayed "
        "every frame)")

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`SettingError` (a ``ValueError``) naming the first field whose value is not finite or not one its
        metadata accepts."""
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise SettingError(f.name, value, "must be finite")
            allowed = f.metadata["doc"].allowed
            if not allowed.accepts(value):
                raise SettingError(f.name, value, f"must be {allowed.rule()}")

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
    def from_mapping(cls, values: dict, source: str = "settings", spell=None) -> "SolverConfig":
        """Build from a name -> value mapping (TOML table, USD attributes, --set), converting types;
        an unknown name or a value out of range raises InputError naming ``source`` and the setting
        as ``spell(name)`` spells it there (the USD attribute for a prim; default the name)."""
        known = {f.name: f for f in fields(cls)}
        kwargs = {}
        for name, value in values.items():
            if name not in known:
                raise InputError(f"{setting_origin(source, name, value, spell)}: unknown solver setting; "
                                 f"{_unknown_hint(name, known)}")
            kwargs[name] = _coerce(known[name], value, setting_origin(source, name, value, spell))
        try:
            return cls(**kwargs)
        except SettingError as error:
            raise InputError(f"{setting_origin(source, error.field, error.value, spell)}: {error.reason}") from None

    def updated(self, values: dict, source: str = "settings", spell=None) -> "SolverConfig":
        """A copy with the name -> value mapping applied (same checks as :meth:`from_mapping`)."""
        known = {f.name for f in fields(self)}
        for name, value in values.items():
            if name not in known:
                raise InputError(f"{setting_origin(source, name, value, spell)}: unknown solver setting; "
                                 f"{_unknown_hint(name, known)}")
        merged = dataclasses.asdict(self)
        merged.update(values)
        return SolverConfig.from_mapping(merged, source, spell)


# A field declared without _setting() would have no meaning, range or reference entry.
_UNDOCUMENTED = [f.name for f in fields(SolverConfig) if "doc" not in f.metadata]
if _UNDOCUMENTED:
    raise TypeError(f"SolverConfig fields {', '.join(_UNDOCUMENTED)} must be declared with _setting(default, "
                    "group, meaning, allowed, unit)")


def setting_docs() -> dict[str, tuple[object, SettingDoc]]:
    """Every setting, in the class's order: name -> (default, what it means and accepts)."""
    return {f.name: (f.default, f.metadata["doc"]) for f in fields(SolverConfig)}


#: The settings of the iteration loop alone (their groups in the table above): a second solver on a
#: bound mesh may take other values of these (``Deformer.with_loop_settings``); the others shape the bind.
LOOP_SETTINGS = frozenset(name for name, (_, doc) in setting_docs().items()
                          if doc.group in ("Iteration control", "Chebyshev", "Safeguard"))


def _field_list() -> str:
    lines, group = [], None
    for name, (default, doc) in setting_docs().items():
        if doc.group != group:
            group = doc.group
            lines.append(f"\n    {group}")
        unit = f", {doc.unit}" if doc.unit else ""
        lines.append(f"        {name} = {default!r} ({doc.allowed.rule()}{unit}): {doc.meaning}.")
    return "\n".join(lines)


if SolverConfig.__doc__:  # None under python -OO
    SolverConfig.__doc__ += "\n" + _field_list() + "\n"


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


#: How the command line's settings are named in messages: ``--set NAME=VALUE``.
CLI_SOURCE = "--set"


def setting_origin(source: str, name: str, value, spell=None) -> str:
    """Where a setting's value came from, as a message starts: ``--set solver=gauss``, ``prim /Body:
    pyramid:solver = 'gauss'``, ``--config shot.toml: solver = 'gauss'`` (``spell`` gives the name
    as written there)."""
    if source == CLI_SOURCE:
        return f"--set {name}={value}"
    return f"{source}: {(spell or str)(name)} = {value!r}"


def _unknown_hint(name: str, known) -> str:
    """What to write instead of an unknown setting name: its new name, its closest match, or the list."""
    if name in RENAMED_SETTINGS:
        return f"it was renamed {RENAMED_SETTINGS[name]}"
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.75)
    return f"did you mean {close[0]}?" if close else f"known: {', '.join(known)}"


def canonical_setting_names(values: dict, source: str) -> tuple[dict, list[str]]:
    """``values`` with USD spellings (``attractWeight``, ``pyramid:attractWeight``) read as the
    setting they spell, and a hint for each one so read (other names are left for
    :meth:`SolverConfig.from_mapping` to refuse)."""
    known = {f.name for f in fields(SolverConfig)}
    canonical, hints = {}, []
    for name, value in values.items():
        spelled = snake_case(name[len(USD_SETTING_PREFIX):] if name.startswith(USD_SETTING_PREFIX) else name)
        if name not in known and spelled in known:
            hints.append(f"{source} {name}: read as {spelled} ({name} is the USD spelling, for the skin prim's "
                         f"{usd_setting_name(spelled)}; here the setting is {spelled})")
            name = spelled
        canonical[name] = value
    return canonical, hints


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
        raise InputError(f"{source}: expects {_KIND_NAMES.get(kind, kind.__name__)}") from None


_KIND_NAMES = {bool: "true or false", int: "a whole number", float: "a number", str: "a word"}


OUTPUT_SUFFIXES = (".usd", ".usdc", ".usda")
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
                prim_path: str, config_path: Path | None, preset: str | None = None,
                cli_source: str = "--set") -> SolverConfig:
    """The preset < ``pyramid:*`` attributes on the prim < the TOML file < its mesh table < flags
    (:func:`skin_settings` without the preset's name)."""
    return skin_settings(prim_settings, file_settings, mesh_settings, cli_settings, prim_path, config_path, preset,
                         cli_source)[0]


def skin_settings(prim_settings: dict, file_settings: dict, mesh_settings: dict, cli_settings: dict,
                  prim_path: str, config_path: Path | None, preset: str | None = None,
                  cli_source: str = "--set") -> tuple[SolverConfig, str]:
    """One skin's settings and the name of the preset they start from.

    The preset is the one named last of: the prim's ``pyramid:preset`` (``prim_settings["preset"]``),
    the TOML file's ``preset``, its mesh table's ``preset``, ``--preset`` (``preset``); ``production``
    (the defaults) when none is.  Over it, as for every setting: the prim's ``pyramid:*`` attributes
    < the TOML file < its mesh table < flags (or a Python caller's settings: ``cli_source`` names
    them).  A bad name or value is an InputError naming where it came from: the prim's attribute,
    the file and key, or the flag."""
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
    config = SolverConfig.from_mapping(PRESETS[chosen], source=f"preset {chosen}")
    if prim_settings:
        config = config.updated(prim_settings, source=f"prim {prim_path}", spell=usd_setting_name)
    if file_settings:
        config = config.updated(file_settings, source=f"--config {config_path}")
    if mesh_settings:
        config = config.updated(mesh_settings, source=f'--config {config_path} [mesh."{prim_path}"]')
    if cli_settings:
        config = config.updated(cli_settings, source=cli_source)
    return config, chosen


def preset_overrides(config: SolverConfig, preset: str) -> dict:
    """The settings of ``config`` that differ from preset ``preset``'s (what the report lists beside
    the preset's name)."""
    base = dataclasses.asdict(SolverConfig.preset(preset))
    return {name: value for name, value in dataclasses.asdict(config).items() if base[name] != value}
