"""The substep rows of the study (benchmarks/study_substeps.py) on their tiny configuration: finite
figures, a fast collider that the skin meets differently with one pass-1 step than with the
reference's, no vertex inside it at any count (while the unsolved input has some), and dynamics
errors that fall as the substeps rise."""

import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import study_substeps  # noqa: E402

FIGURES = ("ms_per_frame", "solve_ms_per_frame", "error_max", "error_rms", "strain_rms", "strain_p99",
           "dihedral_rms_deg", "volume_change")


def test_the_tiny_substep_study_runs_and_its_rows_make_sense(tmp_path):
    output = tmp_path / "substeps.json"
    assert study_substeps.main(["--tiny", "--output", str(output)]) == 0
    results = json.loads(output.read_text())
    assert set(results["machine"]) >= {"device", "cpu", "warp", "commit", "date"}
    counts = [*study_substeps.TINY["substeps"], study_substeps.TINY["reference_substeps"]]
    shots = results["shots"]
    assert set(shots) == {"collision", "dynamics"}
    for shot in shots.values():
        rows = {row["substeps"]: row for row in shot["rows"]}
        assert list(rows) == counts
        for row in rows.values():
            for name in FIGURES:
                assert isinstance(row[name], float) and math.isfinite(row[name]), (shot["kind"], row["substeps"], name)
            assert row["finite"] and row["rollbacks"] == 0 and row["folds"] >= 0
        reference = rows[counts[-1]]
        assert reference["reference"] and reference["error_max"] == 0.0 and reference["vertices_off"] == 0
        assert math.isfinite(shot["reference_change_rms"]) and shot["reference_change_max"] >= shot["reference_change_rms"]

    collision = {row["substeps"]: row for row in shots["collision"]["rows"]}
    # The pusher is inside the unsolved input, and at no substep count inside the output.
    assert shots["collision"]["input_penetrations"] > 0
    assert all(row["penetrations"] == 0 and row["max_penetration_depth"] == 0.0 for row in collision.values())
    assert all(row["contacts_per_frame"] > 0 for row in collision.values())
    # One pass-1 step meets the fast collider elsewhere, beyond what the reference itself moves when
    # its steps are doubled, and the error falls as the steps rise (the skin the collider pushes
    # ahead slides round it, wherever its steps fall; RESULTS.md).
    assert collision[1]["error_rms"] > 2.0 * shots["collision"]["reference_change_rms"]
    assert collision[1]["vertices_off"] > 0
    errors = [row["error_rms"] for row in shots["collision"]["rows"] if not row["reference"]]
    assert all(later < earlier for earlier, later in zip(errors, errors[1:])), errors

    dynamics = [row for row in shots["dynamics"]["rows"] if not row["reference"]]
    for measure in ("error_rms", "error_max"):
        errors = [row[measure] for row in dynamics]
        assert all(later < earlier for earlier, later in zip(errors, errors[1:])), (measure, errors)
    assert dynamics[0]["error_rms"] > 2.0 * dynamics[-1]["error_rms"]
    assert all(row["max_lag_share"] > 0.0 for row in shots["dynamics"]["rows"])
    assert (tmp_path / "substeps.csv").read_text().count("\n") == 2 * len(counts) + 1
