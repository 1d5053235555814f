"""Every command line the documentation shows parses with the parser it names.

The README, docs/*.md and the model card show a few hundred `dreamx-phi ...` and `python -m
bench.X ...` lines, which a reader copies. Each is parsed (not run) by the real argument parser:
a renamed or removed option, or a bad choice, fails here instead of in a reader's shell. Lines in
fenced blocks must parse whole; inline mentions (`dreamx-phi convert` in a sentence) may leave out
required arguments but not use options that do not exist. Lines holding `...` or a shell
variable are sketches and are skipped; `[--flag X]` is read as the option it marks optional.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import re
import shlex
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from dreamx_phi_ros.cli import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")),
        ROOT / "dreamx_phi_ros" / "default_model" / "MODEL_CARD.md", ROOT / "bags" / "README.md"]
COMMAND = re.compile(r"(?:^|\s)((?:\S*/)?dreamx-phi\s.*|python3? -m bench\.\w+.*)$")
# A placeholder where a number belongs (`--layers N`) is not an error of the documentation.
PLACEHOLDER = re.compile(r"invalid \w+ value: '[A-Z_]+'")


@dataclass(frozen=True)
class DocCommand:
    line: int
    inline: bool
    text: str


def doc_commands(text: str) -> Iterator[DocCommand]:
    """The command lines of one Markdown file: fenced lines (continuations joined) and inline code."""
    in_block = False
    pending, start = "", 0
    for number, raw in enumerate(text.splitlines(), start=1):
        if raw.strip().startswith("```"):
            in_block, pending = not in_block, ""
            continue
        pieces: list[tuple[bool, str]]
        if in_block:
            start = start if pending else number
            if raw.rstrip().endswith("\\"):
                pending += raw.rstrip()[:-1] + " "
                continue
            pieces, pending = [(False, pending + raw)], ""
        else:
            pieces = [(True, m.group(1)) for m in re.finditer(r"`([^`]+)`", raw)]
        for inline, piece in pieces:
            piece = re.sub(r"(^|\s)#.*$", "", piece)
            for part in re.split(r"&&|;|\|", piece):
                match = COMMAND.search(part.strip())
                if match and "..." not in match.group(1) and "$" not in match.group(1):
                    yield DocCommand(number if inline else start, inline, " ".join(match.group(1).split()))


class _ParsedError(Exception):
    """Raised in place of running a bench once its arguments parsed."""


def _parse_error(argv: list[str], parse: Any) -> str | None:
    """The parser's last error line for ``argv``, or None when it parses (or asks for --help)."""
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        try:
            parse(argv)
        except _ParsedError:
            return None
        except SystemExit as exit_:
            if exit_.code == 0:
                return None
            return stderr.getvalue().strip().splitlines()[-1]
    return None


def command_error(command: DocCommand, monkeypatch: pytest.MonkeyPatch) -> str | None:
    tokens = shlex.split(command.text.replace("[", " ").replace("]", " "))
    if tokens[0].endswith("dreamx-phi"):
        argv = tokens[1:]
        if not argv or argv[0] not in COMMANDS:
            return None if not argv or argv[0].startswith("-") else f"no subcommand {argv[0]!r}"
        error = _parse_error(argv, build_parser(argv[0]).parse_args)
    else:
        module = importlib.import_module(tokens[2])
        if "parse_args(" not in Path(module.__file__ or "").read_text():  # takes no arguments
            return f"{tokens[2]} takes no arguments" if tokens[3:] else None
        original = argparse.ArgumentParser.parse_args

        def parse_then_stop(self: argparse.ArgumentParser, args: Any = None,
                            namespace: Any = None) -> argparse.Namespace:
            original(self, tokens[3:], namespace)
            raise _ParsedError

        with monkeypatch.context() as patch:
            patch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
            error = _parse_error(tokens[3:], lambda _: module.main())
    if error is None or PLACEHOLDER.search(error):
        return None
    if command.inline and ("are required" in error or "expected" in error):
        return None
    return error


def test_doc_commands_are_found() -> None:
    """The extraction finds the documented commands (a broken pattern would pass every file)."""
    found = [c for doc in DOCS if doc.exists() for c in doc_commands(doc.read_text())]
    assert len([c for c in found if not c.inline]) > 100
    assert any(c.text.startswith("python -m bench.") for c in found)
    sample = "```sh\ndreamx-phi eval --out OUT \\\n    --clips 2  # a comment\n```\nsee `dreamx-phi score`\n"
    assert list(doc_commands(sample)) == [DocCommand(2, False, "dreamx-phi eval --out OUT --clips 2"),
                                          DocCommand(5, True, "dreamx-phi score")]


def test_a_stale_option_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    stale = DocCommand(1, False, "dreamx-phi eval --out OUT --no-such-option 3")
    assert "unrecognized arguments" in (command_error(stale, monkeypatch) or "")
    stale_bench = DocCommand(1, True, "python -m bench.pool_eval a.json --no-such-option")
    assert "unrecognized arguments" in (command_error(stale_bench, monkeypatch) or "")


@pytest.mark.parametrize("doc", [d for d in DOCS if d.exists()], ids=lambda d: str(d.relative_to(ROOT)))
def test_documented_commands_parse(doc: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    failures = []
    for command in doc_commands(doc.read_text()):
        error = command_error(command, monkeypatch)
        if error is not None:
            failures.append(f"{doc.relative_to(ROOT)}:{command.line}: {command.text}\n    {error}")
    assert not failures, "\n".join(failures)
