"""What a run writes and how it ends when its surroundings fail (issue 25): missing output folders,
provenance and stacked deltas, the delta's size on long shots, a full disk, an input changed under
the run, dead runs' partial files, and what an interrupted dynamic shot keeps."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from usd_test_helpers import write_sheet_stage

from pyramid_warp.cli import main


def _tree(folder: Path) -> list[str]:
    """Every file and folder under ``folder``, relative, sorted (empty folders included)."""
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*"))


# ------------------------------------------------------------------------------------------------
# missing output folders are made, as a render or cache output node makes them


def test_missing_output_folders_are_made_and_named(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_sheet_stage(tmp_path / "shot.usda")
    code = main(["deform", "shot.usda", "-o", "out/deep/shot.usdc", "--report", "reports/shot.json",
                 "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"made folder {tmp_path / 'out'}\n" in err and f"made folder {tmp_path / 'out' / 'deep'}\n" in err
    assert f"made folder {tmp_path / 'reports'}\n" in err
    assert _tree(tmp_path) == ["out", "out/deep", "out/deep/shot.preview.usda", "out/deep/shot.usdc", "reports",
                               "reports/shot.json", "shot.usda"]


def test_a_refused_run_removes_the_folders_it_made(tmp_path, capsys):
    """A failure after the folders were made (here a bad frame mid-shot) leaves the tree as it was."""
    shot = write_sheet_stage(tmp_path / "shot.usda", nan_at=3)
    code = main(["deform", str(shot), "-o", str(tmp_path / "out" / "deep" / "shot.usdc"), "--quiet",
                 "--device", "cpu"])
    assert code == 2 and "frame 3" in capsys.readouterr().err
    assert _tree(tmp_path) == ["shot.usda"]


def test_a_folder_that_cannot_be_made_is_refused_up_front(tmp_path, capsys, monkeypatch):
    shot = write_sheet_stage(tmp_path / "shot.usda")
    real_mkdir = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.name == "deep":
            raise PermissionError(13, "Permission denied")
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    code = main(["deform", str(shot), "-o", str(tmp_path / "out" / "deep" / "shot.usdc"), "--quiet",
                 "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err == (f"pyramid-warp: error: -o {tmp_path / 'out' / 'deep' / 'shot.usdc'}: cannot create folder "
                   f"{tmp_path / 'out' / 'deep'} (Permission denied)\n")
    assert _tree(tmp_path) == ["shot.usda"]  # "out", made on the way, is gone again
