"""The docs show only commands and flags that exist: every `mof …` line in a fenced code block of
README.md and docs/*.md names a subcommand (and, for `mof bench`, a target) of the real CLI, and
every option it shows is in that subcommand's `--help`.

The CLI is read, not restated: each distinct `mof <sub> [<target>]` is run with `--help` in a
process of its own, and the options are taken from what argparse prints.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = sorted([REPO_ROOT / "README.md", *(REPO_ROOT / "docs").glob("*.md")])
FENCE = re.compile(r"^[ \t]*(```|~~~)[^\n]*\n(.*?)^[ \t]*\1[ \t]*$", re.MULTILINE | re.DOTALL)
#: a Markdown indented code block: lines indented by 4+ spaces after a blank line
INDENTED = re.compile(r"(?:\A|\n[ \t]*\n)((?:(?: {4,}|\t)[^\n]*(?:\n|\Z))+)")
#: `mof` at the start of a shell command: at the line's start, after env assignments, `&&`, `;`,
#: `|` or `$(` (not `mof` named in a listing's prose)
COMMAND_START = re.compile(r"(?:^|&&|;|\||\$\()\s*(?:[A-Za-z_][A-Za-z0-9_]*=\S*\s+)*mof\s+(.*)$")
OPTION = re.compile(r"(?<![\w-])(--?[A-Za-z][A-Za-z0-9-]*)")


def _logical_lines(block: str) -> list[str]:
    """The block's lines with continuations joined (a trailing backslash, or a next line that
    goes on with more ``[--option]`` / ``--option``) and comments dropped."""
    out: list[str] = []
    pending = ""
    for raw in block.splitlines():
        if out and not pending and re.match(r"\s+(\[|--)", raw):
            out[-1] += " " + re.sub(r"(^|\s)#.*$", "", raw).strip()
            continue
        line = pending + raw
        if line.rstrip().endswith("\\"):
            pending = line.rstrip()[:-1] + " "
            continue
        pending = ""
        out.append(re.sub(r"(^|\s)#.*$", "", line).strip())
    if pending:
        out.append(pending.strip())
    return out


def doc_commands() -> list[tuple[str, str]]:
    """(where, the text after `mof `) for every `mof …` command line in a fenced block."""
    found = []
    for path in DOC_FILES:
        text = path.read_text()
        fenced = [(m.start(), m.group(2)) for m in FENCE.finditer(text)]
        outside = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)  # keeps line numbers
        indented = [(m.start(1), m.group(1)) for m in INDENTED.finditer(outside)]
        for start, block in fenced + indented:
            first_line = text[:start].count("\n") + 1
            for line in _logical_lines(block):
                line = line.removeprefix("$ ")
                match = COMMAND_START.search(line)
                if match:
                    found.append((f"{path.relative_to(REPO_ROOT)} (block at line {first_line})", match.group(1)))
    return found


def split_command(rest: str) -> tuple[tuple[str, ...], list[str]]:
    """`train tiny --data X [--seed S]` → (("train",), ["--data", "--seed"]); bench keeps its target."""
    cleaned = re.sub(r"[\[\]{}…]|\.\.\.", " ", rest)
    try:
        tokens = shlex.split(cleaned)
    except ValueError:  # an unbalanced quote in a placeholder: split on spaces
        tokens = cleaned.split()
    words = [t for t in tokens if not t.startswith("-")]
    if not tokens or tokens[0].startswith("-"):
        command: tuple[str, ...] = ()
    elif tokens[0] == "bench" and len(words) > 1:
        command = ("bench", words[1])
    else:
        command = (tokens[0],)
    options = []
    for token in tokens:
        if token.startswith("-") and OPTION.fullmatch(token.split("=", 1)[0]):
            options.append(token.split("=", 1)[0])
    return command, options


@cache
def cli_help(command: tuple[str, ...]) -> tuple[int, str]:
    """(exit code, output) of `mof <command> --help`, run as its own process."""
    done = subprocess.run(
        [sys.executable, "-m", "mof_core.cli", *command, "--help"], cwd=REPO_ROOT, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    return done.returncode, done.stdout + done.stderr


def test_the_parser_finds_commands_and_flags() -> None:
    # the parser itself, on lines shaped like the docs'
    assert split_command("train tiny --data X [--set a.b=1 …] [--seed S]") == (("train",), ["--data", "--set", "--seed"])
    assert split_command("bench controller --json [--realtime]") == (("bench", "controller"), ["--json", "--realtime"])
    assert split_command("--help") == ((), ["--help"])
    assert [line.split() for line in _logical_lines("OMP=1 mof sim \\\n  --task x   # comment\nls")] == [
        ["OMP=1", "mof", "sim", "--task", "x"], ["ls"]
    ]
    assert _logical_lines("    mof demos --task t\n          [--json]") == ["mof demos --task t [--json]"]
    assert COMMAND_START.search("OMP_WAIT_POLICY=PASSIVE mof bench policy --json") is not None
    assert COMMAND_START.search("python -m mof_core.experiments.fig1 --out x") is None
    commands = doc_commands()
    # the docs do show commands (a parser that found none would pass everything)
    assert len(commands) >= 10 and {c[0] for _, rest in commands for c in [split_command(rest)[0]] if c} >= {
        "train", "eval", "sim", "demos", "bench"
    }  # fmt: skip


def test_a_missing_flag_or_subcommand_is_caught() -> None:
    code, text = cli_help(("train",))
    assert code == 0 and "--data" in OPTION.findall(text) and "--no-such-flag" not in OPTION.findall(text)
    assert cli_help(("no-such-subcommand",))[0] != 0


@pytest.mark.parametrize("where,rest", doc_commands(), ids=lambda v: str(v)[:60])
def test_every_documented_mof_command_and_flag_exists(where: str, rest: str) -> None:
    command, options = split_command(rest)
    code, text = cli_help(command)
    assert code == 0, f"{where}: `mof {' '.join(command)}` does not exist:\n{text[-800:]}"
    known = set(OPTION.findall(text))
    missing = [o for o in options if o not in known]
    assert not missing, f"{where}: `mof {rest}` shows {missing}, which `mof {' '.join(command)} --help` does not list"
