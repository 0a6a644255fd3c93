"""The options the docs name exist.

Every ``--option`` written as code (in backticks or in a fenced code block) in README.md,
docs/*.md and benchmarks/README.md is checked against the options of the command it is given
to: a picawarp command's argparse parser, built in-process (what its ``--help`` lists), or a
benchmark script's ``add_argument`` calls, read from its source. Which command an option
belongs to:

- on a code line (continuation lines joined), the command named last before it (or, for options
  before any command, the first one named on the line: ``OPTS="--x" benchmarks/y.sh``);
- in an inline code span that names no command, any picawarp command's, or one of a benchmark
  script or command named in the same section (between two headings);
- options of other programs (pip, pytest, colmap, ns-process-data, ...: :data:`EXTERNAL`) are
  not checked.

The help texts themselves (``--help`` of every command, ``--help-advanced``) may name only
options that exist.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import re
from functools import lru_cache
from pathlib import Path
from unittest import mock

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("train", "stylize", "extract", "render", "report", "view", "cubify_mesh",
            "make_dataset", "warm_cache")
# programs that are not picawarp's: their options are theirs to check
EXTERNAL = ("pip", "pytest", "ns-process-data", "colmap", "colmap2nerf.py", "git", "apt-get",
            "apt", "taskset", "nvidia-smi", "tensorboard", "venv", "blender", "g++", "playwright",
            "rembg", "ffmpeg", "nohup", "/usr/bin/time")

OPTION = re.compile(r"(?<![\w\-./])--([a-z][a-z0-9_]*(?:-[a-z0-9_]+)*)")
FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
SPAN = re.compile(r"(`+)(.+?)\1", re.S)
_COMMAND = re.compile(
    r"picawarp[.\-](?P<cmd>[a-z_\-]+)"                                 # python -m picawarp.train, picawarp-train
    r"|(?:^|[\s\"'`(=])(?:\./)?(?P<script>benchmarks/[\w/]+\.(?:py|sh))"  # benchmarks/x.py
    r"|(?:^|(?<=[\s\"'`(/]))(?P<ext>" + "|".join(re.escape(e) for e in EXTERNAL) + r")(?=[\s`\"']|$)")


def doc_files() -> list[Path]:
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks" / "README.md"]
    return [d for d in docs if d.exists()]


# ---- the options of each command -------------------------------------------------------------

class _Parsed(BaseException):
    """Raised in place of parsing: carries the parser a command built."""

    def __init__(self, parser):
        self.parser = parser


@lru_cache(maxsize=None)
def command_parser(name: str) -> argparse.ArgumentParser:
    """The argparse parser of ``python -m picawarp.<name>``, as its ``main`` builds it (no
    subprocess: parsing is intercepted before the command does anything)."""
    module = importlib.import_module(f"picawarp.cli.{name}")

    def capture(parser, *args, **kwargs):
        raise _Parsed(parser)

    with mock.patch.object(argparse.ArgumentParser, "parse_args", capture):
        try:
            module.main([])
        except _Parsed as p:
            return p.parser
    raise AssertionError(f"picawarp.cli.{name}.main did not parse its arguments")


def parser_options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings if s.startswith("--")}


@lru_cache(maxsize=None)
def command_options(name: str) -> frozenset:
    return frozenset(parser_options(command_parser(name)))


def all_command_options() -> frozenset:
    return frozenset().union(*(command_options(c) for c in COMMANDS))


def help_texts() -> dict[str, str]:
    from picawarp.train import config

    texts = {c: command_parser(c).format_help() for c in COMMANDS}
    texts["train --help-advanced"] = config.advanced_help()
    return texts


@lru_cache(maxsize=None)
def script_options(path: Path) -> frozenset:
    """The options a benchmark script accepts: its ``add_argument`` calls (and those of the
    benchmark modules it imports and calls), ``config.add_option`` settings by their flags; a
    shell script takes the options of the benchmark scripts it runs."""
    from picawarp.train import config

    text = path.read_text(encoding="utf-8")
    if path.suffix == ".sh":
        found = set()
        for other in set(re.findall(r"benchmarks/([\w/]+\.(?:py|sh))", text)):
            if (ROOT / "benchmarks" / other) != path and (ROOT / "benchmarks" / other).exists():
                found |= script_options(ROOT / "benchmarks" / other)
        return frozenset(found)
    found = set()
    for node in ast.walk(ast.parse(text)):
        if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute):
            continue
        if node.func.attr == "add_argument":
            found |= {a.value for a in node.args
                      if isinstance(a, ast.Constant) and isinstance(a.value, str) and a.value.startswith("--")}
        elif node.func.attr == "add_option" and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant):
            found |= set(config.option_flags(node.args[1].value))
        elif isinstance(node.func.value, ast.Name):  # a helper module beside the script: field_paths.add_options(p)
            helper = path.parent / f"{node.func.value.id}.py"
            if helper.exists() and helper != path:
                found |= script_options(helper)
    found.add("--help")
    return frozenset(found)


# ---- reading the docs ----------------------------------------------------------------------

def commands_in(text: str) -> list[tuple[int, str]]:
    """(position, command) of every command named in ``text``: ``picawarp:train``,
    ``script:benchmarks/x.py`` or ``external:pip``."""
    found = []
    for m in _COMMAND.finditer(text):
        if m.group("cmd"):
            cmd = m.group("cmd").replace("-", "_")
            if cmd in COMMANDS:
                found.append((m.start(), f"picawarp:{cmd}"))
        elif m.group("script"):
            found.append((m.start("script"), f"script:{m.group('script')}"))
        else:
            found.append((m.start("ext"), f"external:{m.group('ext')}"))
    return found


def allowed(command: str) -> frozenset | None:
    """The options of a command; None: not picawarp's, not checked."""
    kind, name = command.split(":", 1)
    if kind == "picawarp":
        return command_options(name)
    if kind == "script":
        path = ROOT / name
        return script_options(path) if path.exists() else frozenset()
    return None


def check_line(line: str, fallback: frozenset) -> list[str]:
    """The options on one command line that its command does not take."""
    named = commands_in(line)
    bad = []
    for m in OPTION.finditer(line):
        before = [c for pos, c in named if pos < m.start()]
        command = before[-1] if before else (named[0][1] if named else None)
        ok = fallback if command is None else allowed(command)
        if ok is not None and "--" + m.group(1) not in ok:
            bad.append(f"--{m.group(1)} ({command or 'no command named'})")
    return bad


def sections(text: str) -> list[str]:
    """The text cut at its headings (a ``#`` line inside a code block is a comment, not one)."""
    fences = [m.span() for m in FENCE.finditer(text)]
    cuts = [m.start() for m in re.finditer(r"^#{1,6} ", text, flags=re.M)
            if not any(a <= m.start() < b for a, b in fences)]
    bounds = [0, *cuts, len(text)]
    return [text[a:b] for a, b in zip(bounds, bounds[1:])]


def check_text(text: str, fallback: frozenset | None = None) -> list[str]:
    """Every option written as code in a Markdown text that does not exist where it is given;
    ``fallback``: what an option named with no command may be (default: any picawarp
    command's)."""
    fallback = all_command_options() if fallback is None else fallback
    bad = []
    for section in sections(text):
        for block in FENCE.findall(section):
            for line in re.sub(r"\\\n", " ", block).splitlines():
                bad += [f"{b} in: {line.strip()}" for b in check_line(line, fallback)]
        here = set(fallback)  # a span naming no command: any picawarp command's option, or one
        for _, command in commands_in(section):  # of a command or script this section names
            here |= allowed(command) or set()
        for m in SPAN.finditer(FENCE.sub("", section)):
            bad += [f"{b} in: `{m.group(2)}`" for b in check_line(m.group(2), frozenset(here))]
    return bad


# ---- the tests ----------------------------------------------------------------------------------

@pytest.mark.parametrize("doc", doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_options_named_in_docs_exist(doc):
    bad = check_text(doc.read_text(encoding="utf-8"))
    assert not bad, f"{doc.relative_to(ROOT)} names options that do not exist:\n  " + "\n  ".join(bad)


def test_help_texts_name_only_options_that_exist():
    everything = all_command_options()
    for name, text in help_texts().items():
        missing = sorted({"--" + m.group(1) for m in OPTION.finditer(text)} - everything)
        assert not missing, f"{name}: its help names {missing}, which no command takes"


def test_every_command_parser_is_found():
    for name in COMMANDS:
        assert "--help" in command_options(name)
    assert {"--data", "--lambda", "--resume", "--config", "--help-advanced"} <= command_options("train")
    assert "--psnr" in script_options(ROOT / "benchmarks" / "train_speed.py")
    assert "--compile" in script_options(ROOT / "benchmarks" / "train_speed.py")  # through field_paths
    assert "--early-stop-from" in script_options(ROOT / "benchmarks" / "train_speed.py")  # config.add_option
    assert "--psnr" in script_options(ROOT / "benchmarks" / "gpu_time_to_psnr.sh")


@pytest.mark.parametrize("text", [
    "Pass `--no-such-option` to train.",
    "```\npython -m picawarp.train --data x --no-such-option 3\n```\n",
    "```\npython -m picawarp.train --data x \\\n    --no-such-option 3\n```\n",
    "`python -m picawarp.extract RUN --lambda 1`",  # train's option, not extract's
    "`picawarp-render RUN --iters 3`",
    "```\npython benchmarks/train_speed.py --device cpu --no-such-option\n```\n",
    "`python benchmarks/render_speed.py --run RUN --psnr 30`",  # train_speed's option, not render_speed's
    "| `--precision fp32` | the MLP's arithmetic |",  # an advanced setting, not a train option
])
def test_a_made_up_option_fails(text):
    assert check_text(text), f"not caught: {text!r}"


@pytest.mark.parametrize("text", [
    "`python -m picawarp.train --data capture --downscale 4 --out runs/mug`",
    "```\npip install --upgrade pip\npython -m pytest -n 2 --maxfail 1 tests\n```\n",
    "```\nns-process-data images --data photos/ --output-dir capture/\n```\n",
    "`benchmarks/train_speed.py` measures; `--psnr 30 --budget 60` gives the time to a PSNR.",
    "```\nOPTS_a=\"--psnr 99\" benchmarks/gpu_time_to_psnr.sh MESH OUT a_0\n```\n",
    "`python -m picawarp.stylize RUN --lambda 2`; then `python -m picawarp.report RUN --after CKPT`",
])
def test_real_options_pass(text):
    assert not check_text(text)
