"""The documentation as a newcomer meets it: the README's quick start runs as written on a real
character, the README stays short, the generated references (command flags, settings, USD names)
equal what the code states, and the index lists every page."""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom
from usd_test_helpers import asset

from pyramid_warp.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _generator():
    spec = importlib.util.spec_from_file_location("docs_generate", ROOT / "docs" / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def quick_start_commands(text: str) -> list[list[str]]:
    """The commands of the README's quick-start block (the first ``sh`` block under "Quick start"),
    split as a shell would, comments dropped."""
    section = text.split("\n## Quick start\n", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [words for line in block.splitlines() if (words := shlex.split(line, comments=True))]


def test_the_readme_quick_start_runs_as_written_on_a_real_character(tmp_path, monkeypatch, capsys):
    # RiggedSimple, flattened to the quick start's shot.usd (a skinned cylinder, 50 frames); out/ does not exist yet.
    Usd.Stage.Open(str(asset("RiggedSimple.usdz"))).Export(str(tmp_path / "shot.usd"))
    monkeypatch.chdir(tmp_path)
    commands = quick_start_commands(README.read_text())
    assert [c[0] for c in commands] == ["pyramid-warp", "pyramid-warp", "usdview"], commands
    viewed = []
    for words in commands:
        if words[0] == "pyramid-warp":
            assert main(words[1:]) == 0, (words, capsys.readouterr())
        elif words[0] == "usdview":  # no viewer here: what it would open must compose
            viewed += words[1:]
        else:
            subprocess.run(words, cwd=tmp_path, check=True)
    printed = capsys.readouterr().out
    assert "deform" in printed and "out/shot.usdc" in printed
    delta, preview = tmp_path / "out/shot.usdc", tmp_path / "out/shot.preview.usda"
    assert viewed == ["out/shot.preview.usda"] and delta.is_file() and preview.is_file()
    # The preview composes the delta's animated points over every skin of the shot.
    stage = Usd.Stage.Open(str(preview))
    deformed = [prim for prim in stage.Traverse() if prim.IsA(UsdGeom.Mesh)
                and Path(prim.GetAttribute("points").GetPropertyStack()[0].layer.realPath) == delta.resolve()]
    assert deformed, "the preview shows no deformed mesh"
    for prim in deformed:
        points = prim.GetAttribute("points")
        times = points.GetTimeSamples()
        assert len(times) >= 2
        frames = np.array([points.Get(t) for t in times], dtype=np.float64)
        assert np.isfinite(frames).all() and np.abs(frames - frames[0]).max() > 0.0  # the skin moves


def test_the_readme_is_at_most_250_lines():
    assert len(README.read_text().splitlines()) <= 250


def test_the_generated_references_equal_what_the_code_states():
    generate = _generator()
    for name, (relative, _) in generate.BLOCKS.items():
        text = (ROOT / relative).read_text()
        assert f"<!-- generated:{name} -->" in text and f"<!-- end generated:{name} -->" in text, relative
    assert generate.stale_files() == [], "run python docs/generate.py"


def test_a_stale_block_is_found_and_rewritten(tmp_path):
    generate = _generator()
    page = tmp_path / "page.md"
    page.write_text("intro\n<!-- generated:settings -->\n| `iterations` | `21` |\n<!-- end generated:settings -->\nend\n")
    fresh = generate.regenerated(page)
    assert fresh.startswith("intro\n<!-- generated:settings -->\n") and fresh.endswith("<!-- end generated:settings -->\nend\n")
    assert "| `iterations` | `20` |" in fresh and "`21`" not in fresh


def test_the_command_synopsis_lists_every_flag_of_every_command():
    generate = _generator()
    from pyramid_warp.cli import _build_parser

    synopsis = generate.command_synopsis()
    for name, (sub, _) in generate._subcommands(_build_parser()).items():
        assert f"pyramid-warp {name}" in synopsis
        for action in generate._documented(sub):
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert re.search(rf"`[^`]*{re.escape(flag)}\b", synopsis), (name, flag)


def test_the_index_lists_every_page_and_the_readme_links_the_index():
    index = (ROOT / "docs" / "index.md").read_text()
    for page in sorted((ROOT / "docs").glob("*.md")):
        if page.name != "index.md":
            assert f"]({page.name})" in index, f"docs/index.md does not list {page.name}"
    assert "](docs/index.md)" in README.read_text()


def test_every_relative_link_of_the_docs_resolves():
    """A page moved or renamed must not leave a dead link in the README, docs/ or RESULTS.md."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks" / "RESULTS.md"]
    dead = [(page.relative_to(ROOT), target) for page in pages
            for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text())
            if not re.match(r"[a-z]+://", target) and not (page.parent / target).exists()]
    assert dead == []
