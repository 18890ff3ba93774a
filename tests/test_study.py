"""The speed-accuracy study (benchmarks/study.py) runs on its tiny configuration and its rows hold
finite figures, errors that fall with the iterations, and an accuracy target met against the
converged float64 reference."""

import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import study  # noqa: E402

FIGURES = ("ms_per_frame", "ms_per_iteration", "error_rms", "error_max", "remaining_share", "residual",
           "remaining_estimate", "strain_rms", "dihedral_rms_deg", "volume_change")


def test_the_tiny_study_runs_and_its_rows_make_sense(tmp_path):
    output = tmp_path / "study.json"
    assert study.main(["--tiny", "--output", str(output)]) == 0
    results = json.loads(output.read_text())
    assert set(results["machine"]) >= {"device", "cpu", "warp", "commit", "date"}
    (mesh,) = results["meshes"].values()
    rows = mesh["rows"]
    assert len(rows) == sum(len(c.iterations) for c in study.TINY_SWEEP)
    for row in rows:
        for name in FIGURES:
            assert isinstance(row[name], float) and math.isfinite(row[name]), (row["configuration"], name)
        assert row["rollbacks"] == 0 and row["folds"] >= 0
    for solver in ("chebyshev", "jacobi"):
        errors = [r["error_rms"] for r in sorted((r for r in rows if r["configuration"] == solver),
                                                  key=lambda r: r["iterations"])]
        assert all(later < earlier for earlier, later in zip(errors, errors[1:])), (solver, errors)
    by = {(r["configuration"], r["iterations_cap"]): r for r in rows}
    assert by[("chebyshev", 80)]["error_rms"] < 0.7 * by[("jacobi", 80)]["error_rms"]
    target = by[("accuracy 1e-3, float64", 1000)]
    assert target["converged"] and target["iterations"] < 1000 and target["met_accuracy"]
    assert target["estimate_over_error"] >= 1.0
    summary = mesh["estimate"]
    assert summary["rows"] == len(rows) and summary["below"] == sum(r["estimate_over_error"] < 1.0 for r in rows)
    assert (summary["stops"], summary["stops_below"], summary["stops_met"]) == (1, 0, 1)
    assert summary["stops_lowest"] == summary["stops_highest"] == target["estimate_over_error"]
    assert (tmp_path / "study.csv").read_text().count("\n") == len(rows) + 1
