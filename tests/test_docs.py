"""Every command in README.md, docs/, results/README.md and results/notes/ against the code, so the docs cannot drift
from it.

* ``gf fit|validate|test|predict -c CONFIG ...`` with a shipped config: ``--print_config`` (the config and every
  override parse);
* ``gf sample ...``, ``gf sample --task NAME ...``, ``gf evaluate --task NAME ...`` (also under ``torchrun``): the
  command's own parser takes every option and value;
* ``python tools/X.py ...``: the tool exists and its ``--help`` lists every option used;
* ``bash tools/X.sh SUB``: the script exists and has the subcommand;
* the README's Python API block runs (it trains a toy flow for a few seconds);
* every relative link and picture in those docs resolves (a file or folder, and a ``#heading`` where one is named).

Inline code spans are checked the same way where they are complete commands; placeholders (``CONFIG``, ``RUN``,
``...``) make a span a pattern, whose option names alone are checked.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "results" / "README.md",
        *sorted((ROOT / "results" / "notes").glob("*.md"))]
NOTES = ("image.md", "rl.md", "tts.md")  # results/notes/: the narrative behind results/README.md, per task
PLACEHOLDER = re.compile(r"\b(CONFIG|CKPT|CKPT_OR_DIR|RUN|NAME|DIR|FILE|PATH|TASK|OUT|SUB|N|K|W|STEP)\b|\.\.\.|\[|<")


def _fenced_commands(text: str) -> list[str]:
    out = []
    # fences paired in order (a closing ``` is never taken for the opening of the next block); bash/sh/plain blocks
    for lang, block in re.findall(r"^[ \t]*```(\w*)[^\n]*\n(.*?)^[ \t]*```", text, flags=re.S | re.M):
        if lang not in ("", "bash", "sh"):
            continue
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                out += [part.strip() for part in line.split("&&")]
    return out


def _inline_commands(text: str) -> list[str]:
    spans = re.findall(r"`([^`\n]+)`", re.sub(r"```.*?```", "", text, flags=re.S))
    starts = ("gf ", ".venv/bin/gf ", "torchrun ", "python tools/", ".venv/bin/python tools/", "bash tools/")
    return [s.strip() for s in spans if s.strip().startswith(starts)]


def commands() -> list[tuple[str, str, bool]]:
    """``(doc, command, inline)`` of every command the docs give."""
    found = []
    for doc in DOCS:
        text = doc.read_text()
        found += [(doc.name if doc.parent == ROOT else f"{doc.parent.name}/{doc.name}", c, False)
                  for c in _fenced_commands(text)]
        found += [(doc.name if doc.parent == ROOT else f"{doc.parent.name}/{doc.name}", c, True)
                  for c in _inline_commands(text)]
    return found


def _normalize(cmd: str) -> list[str] | None:
    """The argv of a ``gf`` / tool command (torchrun and env assignments stripped), or ``None`` for others."""
    try:
        argv = shlex.split(cmd, comments=True)
    except ValueError:
        return None
    while argv and re.match(r"^[A-Z_][A-Z0-9_]*=", argv[0]):
        argv = argv[1:]
    if argv and argv[0] in ("torchrun", "python", ".venv/bin/python") and "gf.cli" in argv:
        argv = ["gf", *argv[argv.index("gf.cli") + 1:]]
    if argv and argv[0].endswith("bin/gf"):
        argv[0] = "gf"
    if argv and argv[0].endswith("bin/python"):
        argv[0] = "python"
    return argv or None


CMDS = [(doc, c, inline) for doc, c, inline in commands() if _normalize(c) and _normalize(c)[0] in ("gf", "python", "bash")]


def _options(argv: list[str]) -> list[str]:
    return [a.split("=", 1)[0] for a in argv if a.startswith("--")]


def _parse_gf(argv: list[str], pattern: bool) -> None:
    from gf import cli
    from gf.tasks import get_task

    sub = argv[1].replace("\\", "").split("|")[0]  # fit|validate|test|predict in a table: the first
    if sub.endswith(":"):  # a line of output ("gf fit: ..."), not a command
        return
    if sub in ("fit", "validate", "test", "predict"):
        cfg = argv[argv.index("-c") + 1] if "-c" in argv else None
        if pattern or cfg is None or not (ROOT / cfg).is_file():
            return
        rest = [a if a != cfg else str(ROOT / cfg) for a in argv[1:]]
        out = io.StringIO()
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as e:
            cli.main([*rest, "--print_config"])
        assert e.value.code in (0, None), f"gf {' '.join(rest)} --print_config: {out.getvalue()[-400:]}"
        return
    if sub in ("sample", "evaluate"):
        rest = argv[2:]
        if "--task" in rest:
            i = rest.index("--task")
            names = rest[i + 1].replace("\\", "").split("|")  # a pattern's alternatives, toy2d|image|rl|tts
            rest = rest[:i] + rest[i + 2:]
            for name in names[1:]:
                _parse_gf([argv[0], sub, "--task", name, *rest], pattern)
            try:
                task = get_task(names[0])
            except (KeyError, ImportError):  # ImportError: a doc's example package (mypkg.tasks:MyTask)
                if pattern or names[0] not in ("toy2d", "image", "rl", "tts"):
                    return  # a placeholder (NAME) or a task a doc's example package defines
                raise
            parser = cli.evaluate_parser(task) if sub == "evaluate" else cli.task_sample_parser(task)
        else:
            if sub == "evaluate":
                assert pattern, "gf evaluate needs --task"
                return
            parser = cli.sample_parser()
        if pattern:  # a pattern: its option names must exist
            known = {s for a in parser._actions for s in a.option_strings}
            unknown = [o for o in _options(rest) if o not in known and o != "--trust-checkpoint"]
            assert not unknown, f"unknown options {unknown}"
            return
        rest = [a for a in rest if a != "--trust-checkpoint"]
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            try:
                parser.parse_args(rest)
            except SystemExit as e:
                raise AssertionError(err.getvalue().strip()) from e
        return
    if sub == "samplers":  # it only prints: run it
        with contextlib.redirect_stdout(io.StringIO()):
            cli.samplers_main([a for a in argv[2:] if not a.startswith("[")])
        return
    if sub == "select":  # its options must parse (the tables are a doc's placeholders)
        from gf.evaluation.selection import select_parser

        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            try:
                select_parser().parse_args(argv[2:])
            except SystemExit as e:
                raise AssertionError(err.getvalue().strip()) from e
        return
    assert sub in ("-h", "--help"), f"unknown gf subcommand {sub!r}"


@lru_cache(maxsize=None)
def _tool_help(tool: str) -> str:
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / tool), "--help"], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


@pytest.mark.parametrize("doc, cmd, inline", CMDS, ids=[f"{d}:{c[:60]}" for d, c, _ in CMDS])
def test_documented_command(doc, cmd, inline):
    argv = _normalize(cmd)
    pattern = inline or bool(PLACEHOLDER.search(cmd))  # inline spans are often parts of commands
    if argv[0] == "gf":
        _parse_gf(argv, pattern)
    elif argv[0] == "python" and len(argv) > 1 and argv[1].startswith("tools/"):
        tool = Path(argv[1]).name
        assert (ROOT / "tools" / tool).is_file(), f"{doc}: no tools/{tool}"
        help_text = _tool_help(tool)
        missing = [o for o in _options(argv[2:]) if o not in help_text]
        assert not missing, f"{doc}: tools/{tool} has no option(s) {missing}"
    elif argv[0] == "bash" and len(argv) > 1 and argv[1].startswith("tools/"):
        script = ROOT / argv[1]
        assert script.is_file(), f"{doc}: no {argv[1]}"
        if len(argv) > 2 and not PLACEHOLDER.search(argv[2]) and "|" not in argv[2]:
            assert re.search(rf"^\s*(?:[\w-]+\|)*{re.escape(argv[2])}(?:\|[\w-]+)*\)", script.read_text(), flags=re.M), \
                f"{doc}: {argv[1]} has no subcommand {argv[2]!r}"


def test_the_docs_name_their_commands():
    assert len(CMDS) > 40 and sum(1 for _, c, _ in CMDS if " fit " in f" {c} ") >= 5


def test_readme_is_a_guide():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    for needle in ("bash tools/bootstrap.sh && .venv/bin/gf fit -c configs/mnist_fmot.yaml",
                   "bash tools/bootstrap.sh && .venv/bin/python -m pytest -q"):
        assert needle in text
    for doc in ("docs/image.md", "docs/rl.md", "docs/tts.md", "docs/scale.md", "docs/extending.md",
                "results/README.md"):
        assert f"({doc})" in text and (ROOT / doc).is_file()
    for path in re.findall(r"\]\(([^)#]+)\)", text):  # every link and picture resolves
        assert (ROOT / path).exists(), path
    for doc in DOCS:
        log = re.findall(r"\b(issue \d+|this stop|previous stop|earlier stop|the issue's)\b", doc.read_text(), re.I)
        assert not log, f"{doc.name} reads like a development log: {log}"


def test_readme_python_api_block_runs(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Python API.*?```python\n(.*?)```", text, flags=re.S).group(1)
    monkeypatch.chdir(tmp_path)
    code = block.replace("max_steps=500", "max_steps=20")  # the same code, shorter
    exec(compile(code, "README.md (Python API)", "exec"), {"__name__": "readme"})
    assert (tmp_path / "runs" / "api" / "flow.ckpt").is_file()


def _slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(doc: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*#*$", re.sub(r"```.*?```", "", doc.read_text(), flags=re.S), re.M):
        slug = _slug(heading)
        out.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return out


def _links(doc: Path) -> list[str]:
    """The targets of the doc's Markdown links and pictures, code blocks and spans left out."""
    text = re.sub(r"`[^`\n]*`", "", re.sub(r"```.*?```", "", doc.read_text(), flags=re.S))
    return re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text)


def _broken_links(doc: Path) -> list[str]:
    broken = []
    for target in _links(doc):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto: ...
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            broken.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(target)
    return broken


@pytest.mark.parametrize("doc", DOCS, ids=[str(d.relative_to(ROOT)) for d in DOCS])
def test_every_link_resolves(doc):
    assert not _broken_links(doc), f"{doc.relative_to(ROOT)}: broken links {_broken_links(doc)}"


def test_link_check_sees_a_broken_link(tmp_path):
    (tmp_path / "there.md").write_text("# A heading, `code` and 2,500 steps\n")
    doc = tmp_path / "doc.md"
    doc.write_text("[ok](there.md) [ok](there.md#a-heading-code-and-2500-steps) ![ok](there.md)\n"
                   "[gone](notes/missing.md) ![gone](missing.png) [no heading](there.md#nowhere) "
                   "[web](https://example.org/x) `[in code](missing.md)`\n")
    assert _broken_links(doc) == ["notes/missing.md", "missing.png", "there.md#nowhere"]


def test_results_is_a_report():
    """results/README.md is one page per task (table, figure, command); the narrative is in results/notes/."""
    text = (ROOT / "results" / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    for note in NOTES:
        assert (ROOT / "results" / "notes" / note).is_file() and f"(notes/{note})" in text, note
    for folder in ("image", "rl", "tts"):
        assert f"]({folder}/" in text and (ROOT / "results" / folder).is_dir(), folder
    assert len(re.findall(r"^!\[", text, re.M)) >= 3  # a figure per task
    old = re.compile(r"results/(mnist_|eps_dc_probe|diffusers_crosscheck|before_groupnorm_fix)")
    for doc in DOCS:
        assert not old.findall(doc.read_text()), f"{doc.relative_to(ROOT)} names a path from before results/image/"
