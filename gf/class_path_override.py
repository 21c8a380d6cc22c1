"""``--model.class_path X`` on the command line keeps the config's init_args that ``X`` takes (the net too).

jsonargparse, when a command-line option changes a ``class_path`` the config gave, keeps only the prior init_args
that pass validation against the new class, and it validates them before ``${...}`` interpolations are resolved:
``num_classes: ${.....data.init_args.num_components}`` is a string, not an int, so the whole ``net`` was dropped
(``gf fit -c configs/toy2d.yaml --model.class_path gf.diffusion.DiffusionModule`` then failed for want of a net).

:func:`rewrite_class_path_overrides` rewrites such an option, before parsing, into the whole spec::

    --model '{"class_path": X, "init_args": {<the config's init_args that X's constructor takes>},
              "prior_init_args": "discard"}'

so interpolations stay and resolve after every override, as for the config file itself. ``--model.init_args.*``
options given before the class change are moved after it (they still apply). The init_args ``X`` does not take
are dropped with a note on stderr. The same holds for ``--data.class_path``.
"""

from __future__ import annotations

import importlib
import inspect
import json
import sys
from pathlib import Path
from typing import Any, Sequence

from gf.config_errors import config_files

__all__ = ["rewrite_class_path_overrides"]

ROOTS = ("model", "data")


def _override_at(argv: Sequence[str], root: str) -> tuple[int, int, str] | None:
    """``(start, end, class_path)`` of the last bare class-path option for ``root`` in ``argv`` (or ``None``)."""
    found = None
    for i, arg in enumerate(argv):
        opt, eq, value = arg.partition("=")
        if opt not in (f"--{root}.class_path", f"--{root}"):
            continue
        if eq:
            span = (i, i + 1, value)
        elif i + 1 < len(argv):
            span = (i, i + 2, argv[i + 1])
        else:
            continue
        value = span[2].strip()
        # a class path or name, not a dict, a YAML string or a file
        if value and not any(c in value for c in "{}:\n ") and Path(value).suffix not in (".yaml", ".yml", ".json"):
            found = span
    return found


def _config_spec(argv: Sequence[str], root: str) -> dict[str, Any] | None:
    """The ``root`` spec (``{"class_path", "init_args"}``) of the last config file in ``argv`` that gives one."""
    import yaml

    spec = None
    for path in config_files(argv):
        try:
            cfg = yaml.safe_load(path.read_text())
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            return None  # the parser reports it
        value = cfg.get(root) if isinstance(cfg, dict) else None
        if isinstance(value, dict) and "class_path" in value:
            spec = value
    return spec


def _resolve(class_path: str, base: type | None) -> type | None:
    """The class ``class_path`` names (a dotted path, or a bare name of a ``base`` subclass already imported)."""
    if "." in class_path:
        module, _, name = class_path.rpartition(".")
        try:
            obj = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            return None
        return obj if isinstance(obj, type) else None
    if base is None:
        return None
    todo, seen = [base], set()
    while todo:
        cls = todo.pop()
        if cls.__name__ == class_path:
            return cls
        for sub in cls.__subclasses__():
            if sub not in seen:
                seen.add(sub)
                todo.append(sub)
    return None


def _takes(cls: type) -> set[str] | None:
    """The keyword arguments of ``cls``'s constructor (``None``: it takes any, through ``**kwargs``)."""
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params if p.kind is not p.VAR_POSITIONAL}


def rewrite_class_path_overrides(argv: Sequence[str], bases: dict[str, type] | None = None,
                                 prog: str = "gf") -> list[str]:
    """``argv`` with each bare ``--model.class_path X`` (``--model X``, ``--data.class_path X``) that changes the
    config's class replaced by the whole spec keeping the init_args ``X`` takes (module docstring).

    ``bases`` maps a root to its base class, to resolve a bare class name. Unchanged when no config file gives
    the root, when ``X`` is the config's class, or when ``X`` cannot be imported (the parser then reports it).
    """
    argv = list(argv)
    for root in ROOTS:
        span = _override_at(argv, root)
        if span is None:
            continue
        start, end, class_path = span
        prior = _config_spec(argv[:start], root)
        if prior is None or prior.get("class_path") == class_path:
            continue
        base = (bases or {}).get(root)
        cls = _resolve(class_path, base)
        if cls is None or (base is not None and not issubclass(cls, base)):
            continue  # the parser reports it
        full_path = f"{cls.__module__}.{cls.__qualname__}"
        if prior.get("class_path") == full_path:
            continue
        init_args = prior.get("init_args") or {}
        takes = _takes(cls)
        kept = {k: v for k, v in init_args.items() if takes is None or k in takes}
        dropped = [k for k in init_args if k not in kept]
        spec = {"class_path": full_path, "init_args": kept, "prior_init_args": "discard"}
        # --root.init_args.* given before the change still apply: move them after it
        before, moved, i = [], [], 0
        while i < start:
            arg = argv[i]
            if arg.startswith(f"--{root}.init_args."):
                take = 1 if "=" in arg or i + 1 >= start else 2
                moved.extend(argv[i:i + take])
                i += take
                continue
            before.append(arg)
            i += 1
        argv = before + [f"--{root}", json.dumps(spec, default=str)] + moved + argv[end:]
        if dropped:
            print(f"{prog}: --{root}.class_path {full_path}: the config's {root}.init_args "
                  f"{', '.join(dropped)} dropped ({cls.__name__} does not take them); kept "
                  f"{', '.join(kept) or 'none'}", file=sys.stderr)
    return argv
