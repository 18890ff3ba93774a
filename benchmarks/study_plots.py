"""Pictures and tables of the speed-accuracy study (``study.py --plot``): error and skin quality
against time per frame as Pareto fronts per device and mesh, iterations to reach 1e-3, 1e-4 and
1e-5 of the diagonal per solver, time per iteration against vertex count, and what each
constraint term costs and buys.  Needs matplotlib (``pip install ".[bench]"``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

TARGETS = (1e-3, 1e-4, 1e-5)
#: The configurations that differ from production by their solver alone, for the targets' chart.
SOLVERS = ("chebyshev", "jacobi", "chebyshev, rho 0.997", "chebyshev, float64")
#: What each term buys, against production at the same iteration count.
TERMS = ("no edge strain", "no bending", "no volume", "pyramid only")
TERM_FIGURES = (("strain_rms", "strain RMS"), ("dihedral_rms_deg", "dihedral change RMS (deg)"),
                ("volume_change", "volume change"))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")


def pareto_front(times, values) -> np.ndarray:
    """Indices of the points no other point beats on both time and value, by increasing time."""
    order = np.argsort(times, kind="stable")
    front, best = [], np.inf
    for i in order:
        if values[i] < best:
            front.append(i)
            best = values[i]
    return np.array(front, dtype=int)


def iterations_to(rows: list[dict], target: float) -> int | None:
    """The fewest iterations of these rows (one configuration) whose RMS error is at most ``target``;
    None where no row reaches it."""
    reached = [r["iterations"] for r in rows if r["error_rms"] <= target]
    return min(reached) if reached else None


def draw_pareto(study: dict, mesh: dict, folder: Path) -> Path:
    plt = _plt()
    rows = mesh["rows"]
    device = study["machine"]["device"]
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, (key, label) in zip(axes, (("error_rms", "error RMS / diagonal"), ("strain_rms", "edge strain RMS"))):
        labels = sorted({r["configuration"] for r in rows})
        for configuration in labels:
            own = [r for r in rows if r["configuration"] == configuration]
            ax.plot([r["ms_per_frame"] for r in own], [r[key] for r in own], "o-", ms=4, lw=0.8, label=configuration)
        times = np.array([r["ms_per_frame"] for r in rows])
        values = np.array([r[key] for r in rows])
        front = pareto_front(times, values)
        ax.plot(times[front], values[front], "k--", lw=1.5, label="Pareto front")
        if key == "strain_rms":
            ax.axhline(mesh["input_quality"]["strain_rms"], color="grey", lw=1, label="input (LBS)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"ms per frame ({device})")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{mesh['mesh']}: speed against accuracy on {study['machine']['device_name']}")
    fig.tight_layout()
    path = folder / f"study_pareto_{_slug(device)}_{_slug(mesh['mesh'])}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def draw_targets(studies: list[dict], folder: Path) -> Path:
    plt = _plt()
    groups = [(s, m) for s in studies for m in s["meshes"].values()]
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 4.5), squeeze=False)
    for ax, (study, mesh) in zip(axes[0], groups):
        solvers = [c for c in SOLVERS if any(r["configuration"] == c for r in mesh["rows"])]
        width = 0.8 / max(len(solvers), 1)
        cap = max(r["iterations"] for r in mesh["rows"])
        for k, solver in enumerate(solvers):
            own = [r for r in mesh["rows"] if r["configuration"] == solver]
            counts = [iterations_to(own, t) for t in TARGETS]
            xs = np.arange(len(TARGETS)) + k * width
            ax.bar(xs, [c if c is not None else cap for c in counts], width, label=solver,
                   hatch=None, alpha=1.0, edgecolor="k")
            for x, c in zip(xs, counts):
                ax.text(x, c if c is not None else cap, str(c) if c is not None else f">{cap}", ha="center",
                        va="bottom", fontsize=7)
        ax.set_xticks(np.arange(len(TARGETS)) + 0.4 - width / 2)
        ax.set_xticklabels([f"{t:g}" for t in TARGETS])
        ax.set_yscale("log")
        ax.set_xlabel("error RMS target (share of the diagonal)")
        ax.set_ylabel("iterations (the sweep's counts)")
        ax.set_title(f"{mesh['mesh']} ({study['machine']['device']})", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = folder / "study_iterations_to_target.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def draw_time_per_iteration(studies: list[dict], folder: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for study in studies:
        for solver in ("chebyshev", "jacobi"):
            points, times = [], []
            for mesh in study["meshes"].values():
                own = [r for r in mesh["rows"] if r["configuration"] == solver]
                if own:
                    longest = max(own, key=lambda r: r["iterations"])
                    points.append(mesh["points"])
                    times.append(longest["ms_per_iteration"])
            if points:
                order = np.argsort(points)
                ax.plot(np.array(points)[order], np.array(times)[order], "o-",
                        label=f"{solver}, {study['machine']['device']}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("vertices")
    ax.set_ylabel("ms per iteration (production terms)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = folder / "study_time_per_iteration.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def term_rows(mesh: dict, iterations: int) -> list[tuple[str, dict]]:
    """Production and each term-off configuration at ``iterations``, where the sweep has them."""
    by = {(r["configuration"], r["iterations_cap"]): r for r in mesh["rows"]}
    return [(label, by[(label, iterations)]) for label in ("chebyshev",) + TERMS if (label, iterations) in by]


def draw_terms(studies: list[dict], folder: Path, iterations: int = 80) -> Path | None:
    plt = _plt()
    groups = [(s, m) for s in studies for m in s["meshes"].values() if len(term_rows(m, iterations)) > 1]
    if not groups:
        return None
    fig, axes = plt.subplots(len(groups), 1 + len(TERM_FIGURES), figsize=(16, 3.2 * len(groups)), squeeze=False)
    for row_axes, (study, mesh) in zip(axes, groups):
        rows = term_rows(mesh, iterations)
        labels = ["production" if label == "chebyshev" else label for label, _ in rows]
        base = rows[0][1]["ms_per_frame"]
        row_axes[0].barh(labels, [r["ms_per_frame"] / base for _, r in rows], color="tab:grey")
        row_axes[0].set_xlabel(f"time per frame / production's ({iterations} it)")
        row_axes[0].set_title(f"{mesh['mesh']} ({study['machine']['device']})", fontsize=9)
        for ax, (key, name) in zip(row_axes[1:], TERM_FIGURES):
            values = [abs(r[key]) if r.get(key) is not None else 0.0 for _, r in rows]
            ax.barh(labels, values, color="tab:blue")
            reference = mesh["input_quality"].get(key)
            if reference is not None:
                ax.axvline(abs(reference), color="tab:red", lw=1, label="input (LBS)")
                ax.legend(fontsize=7)
            ax.set_xlabel(name)
            ax.set_yticklabels([])
    fig.tight_layout()
    path = folder / "study_terms.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def draw_all(studies: list[dict], folder: Path) -> list[Path]:
    """Every picture of the study files ``studies`` into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = [draw_pareto(s, m, folder) for s in studies for m in s["meshes"].values()]
    paths += [draw_targets(studies, folder), draw_time_per_iteration(studies, folder)]
    terms = draw_terms(studies, folder)
    return paths + ([terms] if terms else [])


def estimate_line(summary: dict) -> str:
    """How often the solver's remaining estimate is below the measured error, and by how much
    (``study.estimate_summary``)."""
    text = (f"The remaining estimate is at or above the measured error in all {summary['rows']} rows"
            if not summary["below"] else
            f"The remaining estimate is below the measured error in {summary['below']} of {summary['rows']} rows; lowest "
            f"{summary['lowest']:.2f} of it ({summary['lowest_row']}); without rollbacks lowest "
            + (f"{summary['lowest_without_rollbacks']:.2f}" if summary["lowest_without_rollbacks"] is not None else "none"))
    if summary["stops"]:
        text += (f". At the {summary['stops']} accuracy stops it reads {summary['stops_lowest']:.2f} to "
                 f"{summary['stops_highest']:.2f} times the error ({summary['stops_below']} below it); "
                 f"{summary['stops_met']} of {summary['stops']} met their target against the reference")
    return text + "."


def markdown(study: dict, iterations=(5, 20, 80, 320)) -> str:
    """RESULTS.md's tables of one study file: per mesh, every row at the usual counts, every
    stopped row (tolerance, accuracy) and every preset, then the iterations to each target per solver."""
    from study import estimate_summary

    machine = study["machine"]
    lines = [f"{machine['device_name']} ({machine['device']}), Warp {machine['warp']}, commit {machine['commit']}, "
             f"{machine['date']}.", ""]
    for mesh in study["meshes"].values():
        refs = "; ".join(f"{', '.join(f'{k} {v}' for k, v in r['energy'].items()) or 'production'}: "
                         f"{r['iterations'] + r['continued_iterations']} it, change {r['continuation_change_rms']:.0e}"
                         for r in mesh["references"])
        lines += [f"**{mesh['mesh']}** ({mesh['points']} vertices, frame {mesh['frame']}; input strain RMS "
                  f"{mesh['input_quality']['strain_rms']:.3f}; references: {refs})", "",
                  "| configuration | it (run) | ms / frame | ms / it | error RMS | error max | of the move |"
                  " estimate / error | strain RMS | dihedral RMS ° | volume | rollbacks |",
                  "|" + " --- |" * 12]
        for r in mesh["rows"]:
            own_count = "accuracy" in r or r["settings"].get("tolerance") or r["configuration"].startswith("preset ")
            if not own_count and r["iterations_cap"] not in iterations:
                continue
            volume = f"{r['volume_change']:+.2%}" if r.get("volume_change") is not None else "-"
            ratio = f"{r['estimate_over_error']:.2f}" if r["estimate_over_error"] is not None else "-"
            lines.append(f"| {r['configuration']} | {r['iterations_cap']} ({r['iterations']}) | {r['ms_per_frame']:.1f} |"
                         f" {r['ms_per_iteration']:.2f} | {r['error_rms']:.1e} | {r['error_max']:.1e} |"
                         f" {r['remaining_share']:.2f} | {ratio} | {r['strain_rms']:.4f} | {r['dihedral_rms_deg']:.2f} |"
                         f" {volume} | {r['rollbacks']} |")
        lines += ["", estimate_line(estimate_summary(mesh["rows"])), "",
                  "| solver | " + " | ".join(f"it to {t:g}" for t in TARGETS) + " |", "|" + " --- |" * (1 + len(TARGETS))]
        for solver in SOLVERS:
            own = [r for r in mesh["rows"] if r["configuration"] == solver]
            if own:
                counts = [iterations_to(own, t) for t in TARGETS]
                cap = max(r["iterations"] for r in own)
                lines.append(f"| {solver} | " + " | ".join(str(c) if c is not None else f"> {cap}" for c in counts) + " |")
        lines.append("")
    return "\n".join(lines)
