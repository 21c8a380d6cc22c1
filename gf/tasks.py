"""Task plugins for ``gf evaluate --task NAME``.

A task is a :class:`Task` subclass registered by name, either with :func:`register_task` or through
the ``gf.tasks`` entry-point group of an installed package (``tasks/`` registers its plugins in
``pyproject.toml``). The core never imports task code directly.

An evaluation task is usually written on the template :class:`gf.evaluation.task.EvaluationTask` (a :class:`Task`
that loads the checkpoint, keys, reuses, writes and prints the rows; the task declares its cells and how to measure
one); :class:`Task` itself asks only for :meth:`Task.add_arguments` and :meth:`Task.run`.
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from importlib import import_module
from importlib.metadata import entry_points
from typing import Any

__all__ = ["Task", "register_task", "known_tasks", "get_task"]

ENTRY_POINT_GROUP = "gf.tasks"
_REGISTRY: dict[str, type["Task"]] = {}


class Task(ABC):
    """An evaluation plugin: declares its command-line options and runs an evaluation."""

    name: str = ""
    description: str = ""
    #: what ``gf sample --task NAME`` does (its ``--help``)
    sample_description: str = ""

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the task's options to ``parser``."""

    @abstractmethod
    def run(self, args: argparse.Namespace) -> Any:
        """Evaluate and write results; return them (e.g. a list of table rows)."""

    #: whether the task has its own ``gf sample --task NAME`` (set by overriding :meth:`sample`)
    @classmethod
    def has_sample(cls) -> bool:
        return cls.sample is not Task.sample

    @classmethod
    def add_sample_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the options of ``gf sample --task NAME`` to ``parser``."""

    def sample(self, args: argparse.Namespace) -> Any:
        """``gf sample --task NAME``: make samples for a person to look at or listen to (optional)."""
        raise NotImplementedError(f"task {self.name!r} has no 'gf sample --task' command")


def register_task(name: str):
    """Class decorator registering a :class:`Task` under ``name``."""

    def deco(cls: type[Task]) -> type[Task]:
        if not (isinstance(cls, type) and issubclass(cls, Task)):
            raise TypeError(f"register_task({name!r}) needs a gf.tasks.Task subclass, got {cls!r}")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def known_tasks() -> list[str]:
    """Names of all registered and installed tasks."""
    return sorted(set(_REGISTRY) | set(_entry_points()))


def get_task(name: str) -> type[Task]:
    """The task class registered as ``name`` (or given as ``package.module:Class``)."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    eps = _entry_points()
    if name in eps:
        cls = eps[name].load()
    elif ":" in name:
        module, attr = name.split(":", 1)
        cls = getattr(import_module(module), attr)
    else:
        known = ", ".join(known_tasks()) or "(none installed)"
        raise KeyError(f"unknown task {name!r}; known tasks: {known}")
    if not (isinstance(cls, type) and issubclass(cls, Task)):
        raise TypeError(f"task {name!r} resolves to {cls!r}, which is not a gf.tasks.Task subclass")
    if not cls.name:
        cls.name = name
    _REGISTRY.setdefault(name, cls)
    return cls
