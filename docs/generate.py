"""Regenerate the parts of the documentation that the code states: the command synopsis in
README.md (from the argparse parser), the settings reference in docs/settings.md (from the
SolverConfig field metadata) and the table of USD names in docs/usd_schema.md (from the schema
table in pyramid_warp/usd/schema.py).

    python docs/generate.py           # rewrite the generated blocks in place
    python docs/generate.py --check   # exit 1 naming every file whose blocks are stale

Each generated block sits between ``<!-- generated:NAME -->`` and ``<!-- end generated:NAME -->``;
the text around it is written by hand.  tests/test_docs.py fails when a block is stale."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pyramid_warp.cli import _build_parser  # noqa: E402
from pyramid_warp.settings import PRESETS, setting_docs  # noqa: E402
from pyramid_warp.usd import schema  # noqa: E402

_BLOCK = re.compile(r"(<!-- generated:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end generated:(?P=name) -->)", re.S)


def _value(action: argparse.Action) -> str:
    """The value a flag takes as the synopsis writes it: ``SPEC``, ``jacobi|chebyshev``, or none."""
    if action.nargs == 0:
        return ""
    if action.metavar:
        return action.metavar
    if action.choices:
        return "|".join(map(str, action.choices))
    return action.dest.upper()


def _flag(action: argparse.Action) -> str:
    """How a flag is written in the usage line: ``--frames SPEC``, ``-o OUTPUT`` (a required one by
    its short name)."""
    if not action.option_strings:
        return action.metavar
    short = [s for s in action.option_strings if len(s) == 2]
    name = short[0] if short and action.required else max(action.option_strings, key=len)
    return f"{name} {_value(action)}".rstrip()


def _usage(prog: str, parser: argparse.ArgumentParser) -> str:
    exclusive = {id(a): group for group in parser._mutually_exclusive_groups for a in group._group_actions}
    words, seen_groups = [prog], set()
    for action in _documented(parser):
        group = exclusive.get(id(action))
        if group is not None:
            if id(group) in seen_groups:
                continue
            seen_groups.add(id(group))
            words.append("[" + " | ".join(_flag(a) for a in group._group_actions) + "]")
            continue
        text = _flag(action)
        repeat = "..." if isinstance(action, argparse._AppendAction) else ""
        words.append(text + repeat if action.required or not action.option_strings else f"[{text}]{repeat}")
    lines, line = [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > 100:
            lines.append(line)
            line = " " * (len(prog) + 1) + word
        else:
            line = f"{line} {word}" if line else word
    return "\n".join([*lines, line])


def _documented(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """The parser's actions a user is told about: not --help, --version or a hidden flag (one kept
    only to say it was renamed)."""
    return [a for a in parser._actions if a.help != argparse.SUPPRESS
            and not isinstance(a, (argparse._HelpAction, argparse._VersionAction))]


def _cell(text: str) -> str:
    """``text`` inside a Markdown table cell, where a bare ``|`` would end the cell."""
    return text.replace("|", "\\|")


def _help(action: argparse.Action) -> str:
    return _cell((action.help or "").replace("%%", "%"))


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, tuple[argparse.ArgumentParser, str]]:
    """Command name -> (its parser, what it does: its description, else its one-line help)."""
    (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {a.dest: a.help for a in commands._choices_actions}
    return {name: (sub, sub.description or helps.get(name, "")) for name, sub in commands.choices.items()}


def command_synopsis() -> str:
    """Every command's usage line and a table of its flags, from the parser ``pyramid-warp`` runs."""
    parser = _build_parser()
    commands = _subcommands(parser)
    usage = [_usage(f"pyramid-warp {name}", sub) for name, (sub, _) in commands.items()]
    out = ["```", *usage, "pyramid-warp --version", "```", ""]
    listed: dict[int, str] = {}  # a flag shared with an earlier command (farm borrows deform's) is listed once
    for name, (sub, what) in commands.items():
        out += [f"`{name}`: {what[:1].upper()}{what[1:]}", "", "| flag | meaning |", "| --- | --- |"]
        shared: dict[str, list[str]] = {}
        for action in _documented(sub):
            flags = f"{', '.join(action.option_strings)} {_value(action)}".strip() or action.metavar
            if id(action) in listed:
                shared.setdefault(listed[id(action)], []).append(f"`{_cell(max(action.option_strings, key=len))}`")
                continue
            listed[id(action)] = name
            out.append(f"| `{_cell(flags)}` | {_help(action)} |")
        for owner, names in shared.items():
            out.append(f"| {', '.join(names)} | as for `{owner}` |")
        out.append("")
    return "\n".join(out)


def _default(value) -> str:
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, str):
        return f'`"{value}"`'
    return f"`{value:g}`" if isinstance(value, float) else f"`{value}`"


def settings_reference() -> str:
    """One table per group of settings, then the presets, from the SolverConfig field metadata."""
    out, group = [], None
    for name, (default, doc) in setting_docs().items():
        if doc.group != group:
            if group is not None:
                out.append("")
            group = doc.group
            out += [f"### {group}", "", "| setting | default | accepts | meaning | on the prim |", "| --- | --- | --- | --- | --- |"]
        unit = f" ({doc.unit})" if doc.unit else ""
        accepts = doc.allowed.rule().replace("'", "`") if doc.allowed.choices else doc.allowed.rule()
        out.append(f"| `{name}` | {_default(default)} | {accepts}{unit} | {doc.meaning} | "
                   f"`{schema.USD_NAME_OF_SETTING[name]}` |")
    out += ["", "### Presets", "", "| preset | changes from the defaults |", "| --- | --- |"]
    for preset, changes in PRESETS.items():
        listed = ", ".join(f"`{k} = {v}`" for k, v in changes.items()) or "none: the defaults"
        out.append(f"| `{preset}` | {listed} |")
    return "\n".join(out) + "\n"


#: Generated block name -> (the file that holds it, its text).
BLOCKS = {
    "commands": ("README.md", command_synopsis),
    "settings": ("docs/settings.md", settings_reference),
    "schema": ("docs/usd_schema.md", schema.markdown_table),
}


def regenerated(path: Path) -> str:
    """``path``'s text with every generated block it holds rendered afresh."""
    def render(match: re.Match) -> str:
        name = match.group("name")
        if name not in BLOCKS:
            raise SystemExit(f"{path}: unknown generated block {name!r}; known: {', '.join(BLOCKS)}")
        return match.group(1) + BLOCKS[name][1]() + match.group(4)

    return _BLOCK.sub(render, path.read_text())


def stale_files() -> list[Path]:
    return [ROOT / f for f in sorted({f for f, _ in BLOCKS.values()})
            if regenerated(ROOT / f) != (ROOT / f).read_text()]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a block is stale")
    args = parser.parse_args(argv)
    stale = stale_files()
    if args.check:
        for path in stale:
            print(f"{path.relative_to(ROOT)}: generated text is stale; run python docs/generate.py", file=sys.stderr)
        return 1 if stale else 0
    for path in stale:
        path.write_text(regenerated(path))
        print(f"rewrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
