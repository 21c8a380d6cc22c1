"""One-line config errors for ``gf fit|validate|test|predict``.

jsonargparse reports a bad config as a usage block and an indented tree of union alternatives. The parser here
(:class:`GFArgumentParser`, LightningCLI's ``parser_class``) raises :class:`ConfigError` instead, whose one-line
message names the key (``model.init_args.net.init_args.widht``), where it was given (``my.yaml line 12`` or the
command line), and what was expected (the keys the class takes, the closest ones first; the type wanted and the
value found). ``gf fit --help`` still prints the full option list.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import re
from pathlib import Path
from typing import Iterable, Sequence

from lightning.pytorch.cli import LightningArgumentParser

from gf.errors import GFError, debug_enabled

__all__ = ["ConfigError", "GFArgumentParser", "describe_config_error", "config_files"]

_MAX_LISTED = 25  # list every key a class takes up to this many, else the closest ones and a pointer to --help


class ConfigError(GFError):
    """A config or command-line option that jsonargparse rejected (one line; exit status 2, a usage error)."""

    exit_code = 2


class GFArgumentParser(LightningArgumentParser):
    """LightningCLI's parser, whose errors are :class:`ConfigError` with one line instead of usage + a tree.

    Nested parsers (``exit_on_error=False``) keep jsonargparse's behaviour, which relies on catching them.
    """

    def error(self, message: str, ex: Exception | None = None):
        if not self.exit_on_error:
            return super().error(message, ex)
        parser = getattr(ex, "subcommand_parser", None) or self
        argv = list(getattr(self, "args", None) or [])
        err = ConfigError(describe_config_error(message, argv, option_keys(parser)))
        if debug_enabled():
            raise err from ex
        raise err from None


def option_keys(parser) -> list[str]:
    """The option keys (``trainer.max_steps``, ``model``, ...) a parser accepts."""
    keys = []
    for action in getattr(parser, "_actions", []):
        dest = getattr(action, "dest", None)
        if dest and dest not in ("help", "config", "print_config") and not dest.startswith("=="):
            keys.append(dest)
    return keys


def config_files(argv: Sequence[str]) -> list[Path]:
    """The config files given with ``-c``/``--config`` in ``argv`` (in order; strings that are not files skipped)."""
    files = []
    for i, arg in enumerate(argv):
        value = None
        if arg in ("-c", "--config") and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith("--config="):
            value = arg.split("=", 1)[1]
        if value is not None and Path(value).is_file():
            files.append(Path(value))
    return files


def _yaml_line(path: Path, parts: Sequence[str]) -> int | None:
    """The line (1-based) of the key ``parts`` (``["model", "init_args", "p_uncnd"]``) in YAML file ``path``."""
    import yaml

    try:
        node = yaml.compose(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    line = None
    for part in parts:
        if not isinstance(node, yaml.MappingNode):
            return None
        for k, v in node.value:
            if isinstance(k, yaml.ScalarNode) and k.value == part:
                node, line = v, k.start_mark.line + 1
                break
        else:
            return None
    return line


def _where(key: str, argv: Sequence[str], value: str | None = None) -> str:
    """Where ``key`` was given: ``"the command line (--key)"``, ``"FILE line N"``, or ``""`` when not found.

    ``value`` (a value the error quotes, e.g. a class path) found on the command line places it there too.
    """
    parts = key.split(".")
    for i, arg in enumerate(argv):
        opt, _, inline = arg.partition("=")
        if not opt.startswith("--"):
            continue
        given = inline if inline else (argv[i + 1] if i + 1 < len(argv) else "")
        if (opt[2:] == key or opt[2:].split(":")[0] == key or opt.endswith("." + parts[-1])
                or (value and given == value and opt[2:].startswith(key))):
            return f"the command line ({opt})"
    for path in reversed(config_files(argv)):  # the last file wins, as in parsing
        line = _yaml_line(path, parts)
        if line is not None:
            return f"{path} line {line}"
    return ""


def _class_params(class_path: str) -> list[str] | None:
    """The constructor parameters of ``class_path`` (``None`` when it cannot be imported or inspected)."""
    module, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
        params = inspect.signature(cls).parameters.values()
    except (ImportError, AttributeError, TypeError, ValueError):
        return None
    return [p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def _expected(leaf: str, candidates: Iterable[str], owner: str) -> str:
    """``"did you mean 'x'? OWNER takes: a, b, c"`` (the closest first; a pointer to --help for long lists)."""
    candidates = list(dict.fromkeys(candidates))
    if not candidates:
        return ""
    close = difflib.get_close_matches(leaf, candidates, n=3, cutoff=0.6)
    hint = f"did you mean {' or '.join(map(repr, close))}? " if close else ""
    if len(candidates) <= _MAX_LISTED:
        return f"{hint}{owner} takes: {', '.join(candidates)}"
    return f"{hint}{owner} takes {len(candidates)} keys (gf fit --help lists them)"


_NOISE = (
    re.compile(r"^Does not validate against any of the Union subtypes"),
    re.compile(r"^Subtypes:"),
    re.compile(r"^Errors:"),
    re.compile(r"^Given value( type)?:"),
    re.compile(r"^Expected a <class 'NoneType'>"),
    re.compile(r"^tip:"),
)


def _walk(message: str) -> tuple[list[str], str | None, str]:
    """``(key parts, innermost class_path, innermost message)`` of a jsonargparse error tree."""
    keys: list[str] = []
    cls = None
    for raw in message.splitlines():
        line = raw.strip()
        if line.startswith("- "):
            line = line[2:].strip()
        if not line or any(p.match(line) for p in _NOISE):
            continue
        m = re.match(r'^Parser key "([^"]+)"(?: element \d+)?:\s*(.*)$', line)
        if m:
            keys.append(m.group(1))
            if m.group(2):
                return keys, cls, m.group(2)
            continue
        m = re.match(r"^Problem with given class_path '([^']+)':\s*(.*)$", line)
        if m:
            cls = m.group(1)
            keys.append("init_args")
            if m.group(2):
                return keys, cls, m.group(2)
            continue
        return keys, cls, line
    return keys, cls, ""


def _type_name(text: str) -> str:
    return re.sub(r"<class '([\w.]+)'>", r"\1", text)


def describe_config_error(message: str, argv: Sequence[str] = (), keys: Sequence[str] = ()) -> str:
    """One line for a jsonargparse error ``message``; ``argv`` finds where a key was given, ``keys`` are the
    option keys of the (sub)command's parser."""
    def located(key: str, text: str, value: str | None = None) -> str:
        where = _where(key, argv, value)
        if where.startswith("the command line"):
            return f"{where[len('the command line ('):-1]} (command line): {text}"
        return f"{where}: {key}: {text}" if where else f"{key}: {text}"

    m = re.match(r"^Subcommand '(\w+)' does not accept option '([^']+)'", message)
    if m:
        key = m.group(2)
        parent, _, leaf = key.rpartition(".")
        siblings = [k[len(parent) + 1:] for k in keys if parent and k.startswith(parent + ".")]
        siblings = [k for k in siblings if "." not in k] or [k for k in keys if "." not in k]
        return located(key, "unknown key; " + _expected(leaf, siblings, parent or f"gf {m.group(1)}"))

    m = re.match(r"^unrecognized arguments: (.*)$", message.strip())
    if m:
        words = m.group(1).split()
        opts = [w for w in words if w.startswith("--")]
        if not opts:
            return f"unrecognized arguments: {m.group(1)}"
        opt = opts[0].split("=", 1)[0]
        key = opt[2:]
        parent, _, leaf = key.rpartition(".")
        siblings = [k[len(parent) + 1:] for k in keys if parent and k.startswith(parent + ".")]
        siblings = [k for k in siblings if "." not in k] or [k for k in keys if "." not in k]
        return f"{opt} (command line): unknown option; " + _expected(leaf, siblings, parent or "the command")

    parts, cls, leaf_msg = _walk(message)
    m = re.match(r"^File does not exist: '?([^']+)'?", leaf_msg)
    if m and parts[:1] == ["config"]:
        return f"config file not found: {m.group(1)}"
    m = re.match(r"^Option '([^']+)' is not accepted", leaf_msg)
    if m:
        key = ".".join(parts + [m.group(1)])
        params = _class_params(cls) if cls else None
        expected = _expected(m.group(1), params or [], cls) if params else ""
        return located(key, "unknown key" + (f"; {expected}" if expected else ""))
    m = re.match(r"^Expected a (.+?)\. Got value: (.*)$", leaf_msg)
    if m:
        key = ".".join(parts)
        return located(key, f"expected {_type_name(m.group(1))}, found {m.group(2)!r}")
    if cls and parts and parts[-1] == "init_args" and leaf_msg:
        key = ".".join(parts[:-1] + ["class_path"])
        return located(key, f"{cls!r}: {leaf_msg}")
    if parts:
        key = ".".join(parts)
        m = re.match(r"^Import path (\S+) ", leaf_msg)
        return located(key, leaf_msg or "invalid value", m.group(1) if m else None)
    return " ".join(line.strip() for line in message.splitlines() if line.strip())


_UNION_TREE = "Does not validate against any of the Union subtypes"


def instantiation_error(exc: BaseException, sections: dict[str, str]) -> GFError | None:
    """A one-line :class:`GFError` for an error a class's constructor raised while the CLI built it, or ``None``.

    jsonargparse wraps such an error (``std must be > 0, got -1.0``) in its tree of union alternatives; this
    returns the constructor's own message, prefixed by the config section and class (``data
    (datamodules.toy2d.Toy2DMixtureDataModule): std must be > 0, got -1.0``). ``sections`` maps a section
    (``model``, ``data``) to its class path.
    """
    if _UNION_TREE not in str(exc):
        return None
    root = exc
    while root.__cause__ is not None or (root.__context__ is not None and not root.__suppress_context__):
        root = root.__cause__ or root.__context__
    if root is exc:
        return None
    m = re.search(r"class_path='([^']+)'", str(exc))
    cls = m.group(1) if m else None
    key = next((k for k, v in sections.items() if cls is not None and v == cls), None)
    where = f"{key} ({cls})" if key else (cls or "a class in the config")
    from gf.errors import one_line

    return GFError(f"{where}: {one_line(root)}")
