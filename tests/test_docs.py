"""The docs stay true: every command they show still runs, every relative link still resolves.

Which lines are commands (the rule, so a doc author knows what is checked):
- Only fenced code blocks count, and only those whose info string is empty or one of
  bash, sh, shell, console. A block tagged anything else (json, python, text, ...) is skipped.
- In a `console` block only lines that start with `$ ` are commands (the rest is output); in the
  others every line whose first word is one of COMMANDS below (after an optional `$ ` or
  `.venv/bin/`). Any other line (a diagram, profiler output, a comment) is not a command.
- A line ending in `\\` goes on on the next line; `# ...` starts a comment.
- Inline code in the prose counts too where it starts with one of COMMANDS (`make demo`,
  `lgrl-trainer eval --agent scripted`); `python` only as `python -m MODULE`, `python -c CODE`
  or `python SCRIPT.py` (a bare "`python -c`" is a mention); `docker` only as `docker compose`.

How each is checked, without running anything long:
- `lgrl-trainer`, `lgrl-planner`, `python -m MODULE`, `python SCRIPT`: the venv's program runs
  with `--help` (after the subcommand, where the line names one) and exits 0, and every
  `--flag` the line shows is in that help (or in the program's own). Placeholders such as ENV, N
  and [--resume] are fine: the line itself is never run.
- `python -c CODE`: runs, with the venv's python (such lines are quick checks, like an import).
- `make TARGET ...`: `make -n TARGET ...` (prints the recipe, runs nothing) exits 0.
- `docker compose ...`: the services it names (`--scale NAME=N`, `up planner`, `run trainer`)
  are services of docker-compose.yml (no docker engine is needed).
- `cp SOURCE DEST`: SOURCE exists.

Links: every `[text](target)`, `![alt](target)` and `<img src>`/`<a href>` of README.md and
docs/*.md outside code, whose target is not a URL, names a file or folder that exists (relative
to the doc's folder); a `#anchor` into a Markdown file names one of its headings.
"""

from __future__ import annotations

import functools
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
VENV_BIN = Path(sys.executable).parent  # the venv the tests run in: `make install` made it
SHELL_INFO = {"", "bash", "sh", "shell", "console"}
COMMANDS = {"lgrl-trainer", "lgrl-planner", "python", "python3", "make", "docker", "cp"}
HELP_TIMEOUT_S = 120  # a cold `--help` imports torch and minigrid; the machine may be busy

FENCE = re.compile(r"^(?P<fence>```+|~~~+)(?P<info>[^\n`]*)\n(?P<body>.*?)^(?P=fence)[ \t]*$", re.M | re.S)
FLAG = re.compile(r"(?<![\w-])--[a-z][\w-]*")
INLINE_CODE = re.compile(r"`[^`]+`")  # one backtick a side is all these docs use; it may wrap a line


@dataclass(frozen=True)
class Command:
    doc: Path
    line: int
    text: str

    def __str__(self) -> str:  # also the test's id: where the command is, and what it says
        return f"{self.doc.relative_to(ROOT).as_posix()}:{self.line}: {self.text}"


# --- finding the commands -------------------------------------------------------------------


def blank(match: re.Match[str]) -> str:
    return "\n" * match.group(0).count("\n")  # what a match held, less all but its line breaks


def without_blocks(text: str) -> str:
    return FENCE.sub(blank, text)


def logical_lines(body: str, first_line: int) -> list[tuple[int, str]]:
    """(line number, text) of a block's lines, a trailing backslash joining a line to the next."""
    out: list[tuple[int, str]] = []
    pending, start = "", first_line
    for n, raw in enumerate(body.splitlines(), first_line):
        if not pending:
            start = n
        if raw.rstrip().endswith("\\"):
            pending += raw.rstrip()[:-1] + " "
            continue
        out.append((start, pending + raw))
        pending = ""
    if pending:
        out.append((start, pending))
    return out


def command_of(text: str, console: bool = False) -> str | None:
    """The command a line shows, or None where the line is no command (see the rule above)."""
    stripped = " ".join(text.split())
    if console and not stripped.startswith("$ "):
        return None
    words = stripped.removeprefix("$ ").split()
    if not words or words[0].removeprefix(".venv/bin/") not in COMMANDS:
        return None
    if words[0] == "docker" and words[1:2] != ["compose"]:
        return None  # `docker run IMAGE ...` needs an engine; only compose lines name our files
    if words[0].endswith(("python", "python3")) and not (
        (len(words) > 2 and words[1] in ("-m", "-c")) or (len(words) > 1 and words[1].endswith(".py"))
    ):
        return None
    return " ".join(words)


def block_commands(text: str) -> list[tuple[int, str]]:
    found = []
    for block in FENCE.finditer(text):
        info = block["info"].strip().split(" ")[0].lower()
        if info not in SHELL_INFO:
            continue
        first = text.count("\n", 0, block.start("body")) + 1
        for n, line in logical_lines(block["body"], first):
            if (command := command_of(line, console=info == "console")) is not None:
                found.append((n, command))
    return found


def inline_commands(text: str) -> list[tuple[int, str]]:
    prose = without_blocks(text)
    found = []
    for span in INLINE_CODE.finditer(prose):
        if (command := command_of(span.group(0).strip("`"))) is not None:
            found.append((prose.count("\n", 0, span.start()) + 1, command))
    return found


def doc_commands(doc: Path) -> list[Command]:
    text = doc.read_text()
    return [Command(doc, n, command) for n, command in sorted(block_commands(text) + inline_commands(text))]


ALL_COMMANDS = [c for doc in DOCS for c in doc_commands(doc)]


# --- checking them --------------------------------------------------------------------------


def words_of(command: Command) -> list[str]:
    try:
        words = shlex.split(command.text, comments=True)
    except ValueError as exc:
        pytest.fail(f"{command}: not a shell line ({exc})")
    words[0] = words[0].removeprefix(".venv/bin/")
    return words


def check_python_code(command: Command, words: list[str]) -> None:
    result = subprocess.run([str(VENV_BIN / "python"), "-c", words[2]], cwd=ROOT, capture_output=True, text=True,
                            timeout=HELP_TIMEOUT_S)  # fmt: skip
    assert result.returncode == 0, f"{command}: exited {result.returncode}:\n{result.stderr[-2000:]}"


def program_of(words: list[str]) -> tuple[list[str], list[str]]:
    """(argv of the venv's program, the words after it)."""
    if words[0] in ("python", "python3"):
        if words[1] == "-m":
            return [str(VENV_BIN / "python"), "-m", words[2]], words[3:]
        return [str(VENV_BIN / "python"), words[1]], words[2:]
    return [str(VENV_BIN / words[0])], words[1:]


@functools.cache
def run_help(argv: tuple[str, ...]) -> subprocess.CompletedProcess[str]:
    # cached: many lines share a program and subcommand, and a cold --help imports torch
    return subprocess.run([*argv, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=HELP_TIMEOUT_S)


def help_text(command: Command, argv: tuple[str, ...]) -> str:
    result = run_help(argv)
    shown = " ".join([Path(argv[0]).name, *argv[1:]])
    assert result.returncode == 0, f"{command}: `{shown} --help` exited {result.returncode}:\n{result.stderr[-2000:]}"
    return result.stdout


def subcommand_of(program_help: str, rest: list[str]) -> str | None:
    """The subcommand the words name, where the program has subcommands (its usage line ends in
    `COMMAND ...` or `{a,b}`): the first word that is not an option or an option's value."""
    usage = program_help.split("\n\n")[0]
    if not re.search(r"(\b[A-Z_]+|\})\s+\.\.\.", usage):
        return None
    takes_value = set(re.findall(r"(--[\w-]+) [A-Z_]+", program_help))
    words = iter(rest)
    for word in words:
        if word in takes_value:
            next(words, None)
        elif not word.startswith("-"):
            return word
    return None


def check_program(command: Command, words: list[str]) -> None:
    argv, rest = program_of(words)
    program = argv[0] if argv[1:2] == ["-m"] else argv[-1]  # the console script, or `python SCRIPT`'s script
    assert (ROOT / program).exists(), f"{command}: no {program} (`make install` makes the venv's programs)"
    texts = [help_text(command, tuple(argv))]
    sub = subcommand_of(texts[0], rest)
    if sub is not None:
        texts.append(help_text(command, (*argv, sub)))
    shown = FLAG.findall(" ".join(words))  # the words, so a flag in a trailing comment is not checked
    missing = [f for f in shown if not any(re.search(re.escape(f) + r"(?![\w-])", t) for t in texts)]
    assert not missing, f"{command}: {' '.join([Path(argv[-1]).name] + ([sub] if sub else []))} has no {', '.join(missing)}"


def check_make(command: Command, words: list[str]) -> None:
    targets = [w for w in words[1:] if not w.startswith("-") and "=" not in w]
    result = subprocess.run(["make", "-n", *targets], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, f"{command}: `make -n` failed:\n{result.stderr[-2000:]}"


COMPOSE_SERVICE_ARGS = {"up", "build", "logs", "ps", "start", "stop", "restart", "pull", "rm"}


def check_compose(command: Command, words: list[str]) -> None:
    services = set(yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"])
    named = [value.split("=")[0] for option, value in zip(words, words[1:]) if option == "--scale"]
    sub, args = (words[2], words[3:]) if len(words) > 2 else ("", [])
    positional = [w for i, w in enumerate(args) if not w.startswith("-") and (i == 0 or args[i - 1] != "--scale")]
    if sub in COMPOSE_SERVICE_ARGS:
        named += positional
    elif sub in ("run", "exec") and positional:
        named.append(positional[0])  # the service; the rest is the command run in it
    unknown = sorted(set(named) - services)
    assert not unknown, f"{command}: docker-compose.yml has no service {', '.join(unknown)} (it has {', '.join(sorted(services))})"


def check_copy(command: Command, words: list[str]) -> None:
    sources = [w for w in words[1:-1] if not w.startswith("-")]
    missing = [s for s in sources if not (ROOT / s).exists()]
    assert not missing, f"{command}: no {', '.join(missing)} in the repository"


def test_the_docs_show_commands() -> None:
    # the rule above finds the README's quick start at least; none found means the rule broke
    assert any(c.doc.name == "README.md" and c.text == "make demo" for c in ALL_COMMANDS), ALL_COMMANDS


@pytest.mark.parametrize("command", ALL_COMMANDS, ids=str)
def test_command_still_runs(command: Command) -> None:
    words = words_of(command)
    if words[0].startswith("python") and words[1] == "-c":
        check_python_code(command, words)
        return
    check = {"make": check_make, "docker": check_compose, "cp": check_copy}.get(words[0], check_program)
    check(command, words)


# --- links ----------------------------------------------------------------------------------

LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_LINK = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=[\"']([^\"']+)[\"']", re.I)
REFERENCE = re.compile(r"^[ \t]{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", re.M)


def prose_of(text: str) -> str:
    """The text without its code (fenced blocks and inline code), line numbers kept."""
    return INLINE_CODE.sub(blank, without_blocks(text))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation dropped (not `_` or `-`),
    spaces to hyphens."""
    text = re.sub(r"[`*]|<[^>]+>", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors_of(doc: Path) -> set[str]:
    return {slug(h) for h in re.findall(r"^#{1,6}\s+(.+?)\s*#*\s*$", without_blocks(doc.read_text()), re.M)}


@dataclass(frozen=True)
class Link:
    doc: Path
    line: int
    target: str

    def __str__(self) -> str:
        return f"{self.doc.relative_to(ROOT).as_posix()}:{self.line}: {self.target}"


def doc_links(doc: Path) -> list[Link]:
    prose = prose_of(doc.read_text())
    links = []
    for pattern in (LINK, HTML_LINK, REFERENCE):
        for m in pattern.finditer(prose):
            target = m.group(1)
            if not re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto: ...
                links.append(Link(doc, prose.count("\n", 0, m.start()) + 1, target))
    return links


ALL_LINKS = [link for doc in DOCS for link in doc_links(doc)]


def test_the_docs_have_links() -> None:
    assert any(link.target.startswith("docs/img/") for link in ALL_LINKS), ALL_LINKS


@pytest.mark.parametrize("link", ALL_LINKS, ids=str)
def test_link_resolves(link: Link) -> None:
    path, _, anchor = link.target.partition("#")
    target = (link.doc.parent / path).resolve() if path else link.doc
    assert target.exists(), f"{link}: no {target.relative_to(ROOT) if target.is_relative_to(ROOT) else target}"
    if anchor and target.suffix == ".md":
        assert anchor in anchors_of(target), f"{link}: {target.name} has no heading #{anchor}"


# --- published agents ---------------------------------------------------------------------------

AGENT_PATH = re.compile(r"results/agents/[\w.-]+/[a-z-]+-s\d+\b")
AGENT_SOURCES = [*DOCS, ROOT / "Makefile", *sorted((ROOT / "results").rglob("README.md"))]
MAX_AGENT_BYTES = 5 * 2**20  # the transfer issue's bound on a published checkpoint


def named_agents() -> list[str]:
    return sorted({m.group(0) for src in AGENT_SOURCES for m in AGENT_PATH.finditer(src.read_text())})


def test_the_docs_name_published_agents() -> None:
    assert "results/agents/keycorridor-tuned/lgrl-s1" in named_agents()


@pytest.mark.parametrize("agent", named_agents())
def test_a_named_agent_is_a_published_run_directory(agent: str) -> None:
    """Every agent a command or a README names is committed as `eval --checkpoint` reads it."""
    run = ROOT / agent
    assert (run / "run.json").is_file() and (run / "checkpoint.pt").is_file(), f"{agent}: no run.json / checkpoint.pt"
    size = (run / "checkpoint.pt").stat().st_size
    assert size <= MAX_AGENT_BYTES, f"{agent}: checkpoint.pt is {size / 2**20:.1f} MiB (at most 5)"
