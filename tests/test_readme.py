"""Every command the README shows runs as written (its flags exist, nothing required is
missing), the test command is what CI runs, and the stations record without ``--record``.

Each command runs in process with ``--help`` appended (argparse then checks the values of
the flags before it, prints the help and exits 0): the program's ``main`` is the one its
console script or ``python3 -m`` calls. A synopsis (``a|b``, ``[--flag X]``) gets ``--help``
alone; its flags must still exist.
"""

from __future__ import annotations

import importlib
import re
import shlex
import shutil
import tomllib
from pathlib import Path

import pytest

from master_station.station import build_parser as master_parser
from plumbing.station import default_record_path
from slave_station.station import build_parser as slave_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
ENDPOINT = "tcp/127.0.0.1:7447"


def code_lines(text: str) -> list[str | None]:
    """The lines of the fenced and indented code blocks, stripped; None between blocks."""
    out: list[str | None] = []
    in_fence = in_indent = False
    prev_blank = True
    for line in text.splitlines():
        if line.strip().startswith("```"):
            in_fence = not in_fence
            out.append(None)
        elif in_fence:
            out.append(line.strip())
        elif line.startswith("    ") and (prev_blank or in_indent):
            in_indent = True
            out.append(line.strip())
        elif line.strip():
            in_indent = False
            out.append(None)
        prev_blank = not line.strip()
    return out


def is_command(text: str) -> bool:
    """A teleop command line (not a line of a program's output, ``teleop-x: ...``)."""
    words = text.split()
    if not words or not (words[0].startswith("teleop-") or text.startswith("python3 -m tools.")):
        return False
    return not (words[0].endswith(":") or (len(words) > 1 and words[1].endswith(":")))


def block_commands(text: str) -> list[str]:
    """Command lines of the code blocks: continuations joined, ``&&`` split, comments and a
    trailing ``&`` dropped."""
    commands, acc = [], ""
    for line in code_lines(text):
        if line is None:
            acc = ""
            continue
        acc = f"{acc} {line}" if acc else line
        if acc.endswith("\\"):
            acc = acc[:-1].rstrip()
            continue
        for part in acc.split("&&"):
            part = part.split(" # ")[0].strip().removesuffix("&").strip()
            if is_command(part):
                commands.append(part)
        acc = ""
    return commands


def table_commands(text: str) -> list[str]:
    """The first code span of each row of the "What is in the box" table."""
    section = text.split("## What is in the box", 1)[1].split("\n## ", 1)[0]
    spans = [re.search(r"`([^`]+)`", row) for row in section.splitlines() if row.startswith("|")]
    return [m.group(1) for m in spans if m and is_command(m.group(1))]


def is_synopsis(words: list[str]) -> bool:
    return any("|" in w or w.startswith("[") or w.endswith(("]", "…")) for w in words)


def entry_point(words: list[str]) -> tuple[object, list[str]]:
    """The ``main`` that runs ``words`` and the arguments it gets."""
    if words[0] == "python3":
        assert words[1] == "-m", words
        return importlib.import_module(words[2]).main, words[3:]
    assert words[0] in SCRIPTS, f"{words[0]} is no console script of pyproject.toml"
    assert shutil.which(words[0]), f"{words[0]} is not on PATH (pip install -e .)"
    module, func = SCRIPTS[words[0]].split(":")
    return getattr(importlib.import_module(module), func), words[1:]


def usage_options(help_text: str) -> tuple[set[str], list[set[str]]]:
    """From a help's usage: the options it requires, and its groups of which one is required.

    Options at bracket depth 0 are required; inside a top-level ``( ... | ... )`` one of them.
    """
    usage = help_text.split("\n\n", 1)[0]
    required: set[str] = set()
    one_of: list[set[str]] = []
    depth, group = 0, None
    for token in re.findall(r"[\[\]()]|--[A-Za-z0-9][\w-]*", usage):
        if token in "[(":
            if token == "(" and depth == 0:
                group = set()
            depth += 1
        elif token in "])":
            depth -= 1
            if token == ")" and depth == 0 and group is not None:
                one_of.append(group)
                group = None
        elif depth == 0:
            required.add(token)
        elif depth == 1 and group is not None:
            group.add(token)
    return required, one_of


def check_runs_as_written(
    command: str, capsys: pytest.CaptureFixture[str], synopsis: bool = False
) -> None:
    words = shlex.split(command)
    main, argv = entry_point(words)
    synopsis = synopsis or is_synopsis(argv)
    flags = set(re.findall(r"--[A-Za-z0-9][\w-]*", " ".join(argv)))
    if synopsis:
        # the subcommand of a synopsis, if it names one (teleop-netem set ...)
        argv = [argv[0]] if argv and re.fullmatch(r"[a-z]+", argv[0]) else []
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--help"])
    out = capsys.readouterr()
    assert exit_.value.code in (0, None), f"{command!r}: {out.err}"
    unknown = flags - set(re.findall(r"--[A-Za-z0-9][\w-]*", out.out))
    assert not unknown, f"{command!r} uses flags its --help does not know: {unknown}"
    required, one_of = usage_options(out.out)
    assert required <= flags, f"{command!r} misses required {required - flags}"
    for group in one_of:
        assert group & flags, f"{command!r} needs one of {group}"


BLOCK_COMMANDS = block_commands(README)
TABLE_COMMANDS = table_commands(README)


def test_the_readme_shows_commands():
    # the extraction finds what a reader sees (guards against a parser that finds nothing)
    assert "python3 -m tools.demo --out runs/demo" in BLOCK_COMMANDS
    assert any(c.startswith("teleop-master --connect tcp/192.0.2.10:7447") for c in BLOCK_COMMANDS)
    assert "teleop-replay recover killed.mcap -o recovered.mcap" in BLOCK_COMMANDS
    assert "teleop-slave --connect ENDPOINT" in TABLE_COMMANDS
    assert len(BLOCK_COMMANDS) >= 20


@pytest.mark.parametrize("command", BLOCK_COMMANDS)
def test_readme_code_block_command_runs_as_written(command, capsys):
    check_runs_as_written(command, capsys)


@pytest.mark.parametrize("command", TABLE_COMMANDS)
def test_readme_table_command_runs_as_written(command, capsys):
    # placeholders (ENDPOINT, DIR, a/b/c): the flags must exist and nothing required miss
    check_runs_as_written(command, capsys, synopsis=True)


def test_the_quick_start_is_what_ci_runs():
    """CI runs the README's test command verbatim; the demo command is one line that runs
    on its own (its flags are checked with the other commands)."""
    quick = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```\n(.*?)\n```", quick, flags=re.S)
    demo, tests = blocks[0].strip(), blocks[1].strip()
    assert "tools.demo" in demo
    assert "\n" not in demo
    assert "pytest" in tests
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert tests in ci


@pytest.mark.parametrize("parser", [slave_parser, master_parser])
def test_a_station_records_without_record_flag(parser):
    # the table's "teleop-slave --connect ENDPOINT" as written: the log goes to runs/
    assert parser().parse_args(["--connect", ENDPOINT]).record is None


def test_default_record_path_is_new_and_under_runs(tmp_path):
    first = Path(default_record_path("slave", str(tmp_path / "runs")))
    assert first.parent == tmp_path / "runs"
    assert re.fullmatch(r"slave-\d{8}-\d{6}\.mcap", first.name)
    first.write_bytes(b"")
    second = Path(default_record_path("slave", str(tmp_path / "runs")))
    assert second != first
    assert not second.exists()
