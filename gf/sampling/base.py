"""The sampler registry: one class per sampler, declaring its name, stages, options and how it samples.

A sampler integrates from ``t = 0`` (noise) to ``t = 1`` (data) a :class:`SamplingProblem` -- the guided field
``u~ = (1 - w) u(x) + w u(x | y)`` (the paper's ``e:tilde_ut``, one NFE per evaluation), and for the samplers that
step on the model's Gaussian path its guided predictions ``(x1_hat, eps_hat)`` (Lemma 1, ``lem:vf_score``) and the
path's scheduler. Each sampler class declares

* ``name`` (and ``aliases``), a one-line ``description``;
* ``stages``: evaluations of the field per step (``None``: adaptive, it chooses its own steps);
* ``kind``: ``"ode"`` (reads only the velocity), ``"path"`` (reads the denoiser and the scheduler) or ``"jump"``
  (reads a two-time model's average velocity ``u(x, t, r)``, :mod:`gf.training.meanflow`);
* ``Options``: a frozen dataclass of its options, each declared with :func:`option` (type, default, help,
  choices, a check, whether the CLI sweeps a comma-separated list of it);
* :meth:`Sampler.stochastic` (whether these options inject noise) and :meth:`Sampler.sample`.

:func:`register_sampler` adds a class. Everything that lists samplers or options is generated from the registry:
:class:`gf.sampling.SampleSpec`'s fields and checks, the ``gf sample`` / ``gf evaluate`` options and their help
(:mod:`gf.evaluation.arguments`), which options a solver reads (:func:`reads`), a row's identity fields
(:func:`spec_field_names`), labels (``SampleSpec.describe``) and the docs' option table (:func:`options_markdown`).
An option shared by several samplers (``temperature``, ``time_grid``) is one :class:`Option` object declared once
(:mod:`gf.sampling.options`); two samplers declaring different options under one name are refused.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, ClassVar

import torch
from torch import Tensor

__all__ = ["Option", "option", "SamplerOptions", "NoOptions", "SamplingProblem", "Sampler", "register_sampler",
           "get_sampler", "sampler_names", "samplers", "all_options", "reads", "readers", "option_of",
           "spec_field_names", "row_value", "options_markdown", "COMMON_FIELDS"]

#: the fields every spec has, whatever the sampler (the row fields before the sampler's options)
COMMON_FIELDS = ("solver", "steps", "guidance", "seed", "precision", "noise_std", "guide")

#: what a sampler reads of a :class:`SamplingProblem` (``Sampler.kind``)
SAMPLER_KINDS = ("ode", "path", "jump")

_order = itertools.count()


@dataclass(frozen=True, eq=False)
class Option:
    """One sampler option: its ``type`` (``float``, ``int`` or ``str``), ``default``, ``help``; ``choices`` (the
    values allowed), ``nullable`` (``None`` allowed, ``none`` on the command line), ``check`` (value -> the
    normalised value or a ``ValueError``), ``sweep`` (the CLI takes a comma-separated list and sweeps it), ``short``
    (its name in :meth:`SampleSpec.describe`), ``omit_default`` (a row leaves it out at its default, so rows written
    before the option existed still match). Options compare by identity: declare a shared one once."""

    type: type
    default: Any
    help: str
    choices: tuple | None = None
    nullable: bool = False
    check: Callable[[Any], Any] | None = None
    sweep: bool = False
    short: str | None = None
    omit_default: bool = False
    order: int = dataclasses.field(default_factory=lambda: next(_order))

    def __call__(self) -> Any:
        """A dataclass field of an ``Options`` class with this option's default."""
        return dataclasses.field(default=self.default, metadata={"gf_option": self})

    def validate(self, name: str, value: Any) -> Any:
        """``value`` checked and normalised, or a ``ValueError`` naming the option and what it takes."""
        if value is None:
            if self.nullable:
                return None
            raise ValueError(f"{name} must be {self.expects()}, got None")
        if self.type is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) and not _is_number_text(value):
                raise ValueError(f"{name} must be {self.expects()}, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        elif self.type is int:
            if isinstance(value, bool) or not _is_integral(value):
                raise ValueError(f"{name} must be {self.expects()}, got {value!r}")
            value = int(value)
        else:
            value = self.type(value)
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"{name} must be one of {', '.join(map(str, self.choices))}, got {value!r}")
        if self.check is not None:
            try:
                value = self.check(value)
            except ValueError as e:
                raise ValueError(f"{name} {e}") from None
        return value

    def expects(self) -> str:
        what = {float: "a number", int: "an integer", str: "a string"}.get(self.type, self.type.__name__)
        if self.choices is not None:
            what = "one of " + ", ".join(map(str, self.choices))
        return what + (" or None" if self.nullable else "")


def _is_integral(value: Any) -> bool:
    try:
        return float(value).is_integer()
    except (TypeError, ValueError):
        return False


def _is_number_text(value: Any) -> bool:
    try:
        float(value)
        return isinstance(value, str)
    except (TypeError, ValueError):
        return False


def option(type: type, default: Any, help: str, **kw: Any):
    """A field of a sampler's ``Options`` dataclass declared in place (an option only this sampler has):
    ``scale: float = option(float, 1.0, "what it scales")``."""
    return Option(type, default, help, **kw)()


def _options_of(options_cls: type) -> dict[str, Option]:
    return {f.name: f.metadata["gf_option"] for f in dataclasses.fields(options_cls) if "gf_option" in f.metadata}


@dataclass(frozen=True)
class SamplerOptions:
    """Base of a sampler's frozen ``Options`` dataclass: each field is checked by its :class:`Option`."""

    def __post_init__(self) -> None:
        for name, opt in _options_of(type(self)).items():
            object.__setattr__(self, name, opt.validate(name, getattr(self, name)))


@dataclass(frozen=True)
class NoOptions(SamplerOptions):
    """A sampler without options."""


@dataclass
class SamplingProblem:
    """What a sampler integrates: the starting noise ``x0`` at ``t = 0``; ``velocity(t, x)``, the guided field
    (one NFE per call); for path samplers ``denoiser(options)`` (a ``(t, x) -> Denoised`` for those options, e.g.
    their clipping) and the path's ``scheduler``; for jump samplers ``average_velocity(t, r, x)``, the guided average
    velocity over ``[t, r]`` of a two-time model (one NFE per call; it raises for a one-time net);
    ``grid(time_grid_name)``, the flow times of ``steps`` steps (``None``: the solver's own uniform grid);
    ``known`` coordinates held fixed; ``generator`` for injected noise."""

    x0: Tensor
    velocity: Callable[[Tensor, Tensor], Tensor]
    steps: int | None = None
    grid: Callable[[str], Tensor | None] | None = None
    denoiser: Callable[[Any], Callable] | None = None
    scheduler: Any = None
    known: Any = None
    generator: torch.Generator | None = None
    return_trajectory: bool = False
    average_velocity: Callable[[Tensor, Tensor, Tensor], Tensor] | None = None

    def time_grid(self, name: str = "uniform") -> Tensor | None:
        return None if self.grid is None else self.grid(name)


class Sampler(ABC):
    """One sampler (module docstring). ``Sampler(options)`` or ``Sampler(**option_values)``."""

    name: ClassVar[str] = ""
    aliases: ClassVar[tuple[str, ...]] = ()
    description: ClassVar[str] = ""
    stages: ClassVar[int | None] = 1
    kind: ClassVar[str] = "ode"
    Options: ClassVar[type] = NoOptions
    #: the training objective (class name) whose models alone this sampler samples; ``None``: any model
    for_objective: ClassVar[str | None] = None

    def __init__(self, options: SamplerOptions | None = None, /, **values: Any) -> None:
        if options is None:
            try:
                options = self.Options(**values)
            except TypeError:
                unknown = sorted(set(values) - set(_options_of(self.Options)))
                raise TypeError(f"sampler {self.name!r} has no option(s) {unknown}; its options: "
                                f"{', '.join(_options_of(self.Options)) or 'none'}") from None
        elif values:
            options = dataclasses.replace(options, **values)
        self.options = options

    @classmethod
    def stochastic(cls, options: SamplerOptions) -> bool:
        """Whether sampling with ``options`` injects noise along the way (beyond the starting noise)."""
        return False

    @abstractmethod
    def sample(self, problem: SamplingProblem):
        """Integrate ``problem`` from ``t = 0`` to ``t = 1``; a :class:`gf.sampling.ode.ODESolution` whose ``nfe``
        counts the evaluations of the guided field."""


_SAMPLERS: dict[str, type[Sampler]] = {}
_PRIMARY: list[str] = []


def register_sampler(cls: type[Sampler]) -> type[Sampler]:
    """Class decorator adding ``cls`` (and its aliases) to the registry. Refuses a taken name and an option whose
    declaration differs from another sampler's option of the same name."""
    if not (isinstance(cls, type) and issubclass(cls, Sampler)) or not cls.name:
        raise TypeError(f"register_sampler needs a Sampler subclass with a name, got {cls!r}")
    if cls.kind not in SAMPLER_KINDS:
        raise ValueError(f"sampler {cls.name!r}: kind must be one of {', '.join(SAMPLER_KINDS)}, got {cls.kind!r}")
    if not (dataclasses.is_dataclass(cls.Options) and issubclass(cls.Options, SamplerOptions)):
        raise TypeError(f"sampler {cls.name!r}: Options must be a frozen dataclass subclassing SamplerOptions")
    known = all_options()
    for name, opt in _options_of(cls.Options).items():
        if name in COMMON_FIELDS:
            raise ValueError(f"sampler {cls.name!r}: option {name!r} is a field every spec has")
        if name in known and known[name] is not opt:
            raise ValueError(f"sampler {cls.name!r} declares its own option {name!r}, but another sampler has one of "
                             f"that name: share the declaration (gf.sampling.options) or rename it")
    for n in (cls.name, *cls.aliases):
        if n in _SAMPLERS and _SAMPLERS[n] is not cls:
            raise ValueError(f"a sampler named {n!r} is already registered ({_SAMPLERS[n].__qualname__})")
    global _ALL_OPTIONS
    for n in (cls.name, *cls.aliases):
        _SAMPLERS[n] = cls
    _ALL_OPTIONS = None
    if cls.name not in _PRIMARY:
        _PRIMARY.append(cls.name)
    return cls


def unregister_sampler(name: str) -> None:
    """Remove a sampler and its aliases (tests that register a toy sampler)."""
    global _ALL_OPTIONS
    cls = _SAMPLERS.get(name)
    for n in [k for k, v in _SAMPLERS.items() if v is cls]:
        del _SAMPLERS[n]
    _ALL_OPTIONS = None
    if name in _PRIMARY:
        _PRIMARY.remove(name)


def sampler_names(aliases: bool = True) -> tuple[str, ...]:
    """Every registered name (with the aliases, or only each class's own name)."""
    return tuple(_SAMPLERS) if aliases else tuple(_PRIMARY)


def samplers() -> dict[str, type[Sampler]]:
    """``name -> class`` for every name and alias."""
    return dict(_SAMPLERS)


def get_sampler(name: str) -> type[Sampler]:
    """The class of sampler ``name``, or a ``ValueError`` listing the known ones."""
    try:
        return _SAMPLERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown solver {name!r}; known solvers: {', '.join(_SAMPLERS)}") from None


_ALL_OPTIONS: dict[str, Option] | None = None  # all_options() until the registry changes


def all_options() -> dict[str, Option]:
    """``name -> Option`` of every registered sampler's options, in declaration order (a copy; computed once per
    change of the registry, since specs ask for it on every construction)."""
    global _ALL_OPTIONS
    if _ALL_OPTIONS is None:
        seen: dict[str, Option] = {}
        for cls in _SAMPLERS.values():
            for name, opt in _options_of(cls.Options).items():
                seen.setdefault(name, opt)
        _ALL_OPTIONS = dict(sorted(seen.items(), key=lambda kv: kv[1].order))
    return dict(_ALL_OPTIONS)


def option_of(name: str) -> Option:
    return all_options()[name]


def reads(solver: str) -> tuple[str, ...]:
    """The options ``solver`` reads (in declaration order)."""
    mine = _options_of(get_sampler(solver).Options)
    return tuple(n for n in all_options() if n in mine)


def readers(name: str) -> tuple[str, ...]:
    """The samplers (own names) that read option ``name``."""
    return tuple(n for n in _PRIMARY if name in _options_of(_SAMPLERS[n].Options))


def spec_field_names() -> tuple[str, ...]:
    """Every field a spec has and a row may record: :data:`COMMON_FIELDS`, then every sampler option."""
    return COMMON_FIELDS + tuple(all_options())


def row_value(row: dict, name: str) -> Any:
    """``row[name]``, or where a row lacks it the option's default when the option is left out of rows at its
    default (``time_grid`` ``uniform``), else ``None`` (the row's sampler does not read it)."""
    if name in row:
        return row[name]
    opt = all_options().get(name)
    return opt.default if opt is not None and opt.omit_default else None


def options_markdown() -> str:
    """The docs' table of the sampler options (docs/evaluation.md embeds it; a test compares the two)."""
    lines = ["| option | type | default | read by | what it does |", "|---|---|---|---|---|"]
    for name, opt in all_options().items():
        flag = "--" + name.replace("_", "-")
        kind = ("list of " if opt.sweep else "") + (
            " \\| ".join(map(str, opt.choices)) if opt.choices else opt.type.__name__)
        default = "none" if opt.default is None else opt.default
        lines.append(f"| `{flag}` | {kind} | `{default}` | {', '.join(readers(name))} | "
                     f"{opt.help.replace('|', chr(92) + '|')} |")
    rows = ["", "| sampler | aliases | NFE per step | options |", "|---|---|---|---|"]
    for n in _PRIMARY:
        cls = _SAMPLERS[n]
        rows.append(f"| `{n}` | {', '.join(cls.aliases) or '-'} | "
                    f"{cls.stages if cls.stages is not None else 'adaptive'} | "
                    f"{', '.join(_options_of(cls.Options)) or '-'} |")
    return "\n".join(lines + rows) + "\n"
