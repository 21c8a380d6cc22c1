"""``SampleSpec``: how to sample, passed per call, and the one rule that turns an NFE budget into steps.

A spec is frozen: the sampler (``solver`` and its ``steps``), the guidance weight or schedule (``w = 1`` is
unguided; the paper's ``(1 - w) u(x) + w u(x | y)``), the evaluation's base ``seed`` (:mod:`gf.seeds`), the
network's ``precision``, the starting-noise std ``noise_std`` (the paper's nu) -- :data:`COMMON_FIELDS` -- and a
value for every option of every registered sampler (:mod:`gf.sampling.base`; ``temperature``, ``clip_x1``,
``time_grid``, the SDE's, the adaptive methods' tolerances, ...), each checked by its declaration. A new sampler
option is one declaration in its sampler's ``Options``: the spec takes it as a keyword, checks it, and its rows
record it.

It travels to :meth:`gf.module.GuidedFlowModule.sample` with each call (``module.sample(cond, spec=spec)``);
nothing is set on a loaded module. A module's default is its ``sampling`` spec
(:meth:`~gf.module.GuidedFlowModule.default_spec`); an evaluation replaces the fields it sweeps
(``spec.replace(solver="sde", temperature=0.5)``).

:meth:`SampleSpec.fields` is what a result row records and what its resume key hashes: the common fields and the
options the solver reads (a temperature means nothing to ``euler``), so two specs that sample alike have the same
fields.
"""

from __future__ import annotations

import numbers
import re
from dataclasses import dataclass
from typing import Any, Mapping

from gf.guidance.schedules import guidance_label, parse_guidance
from gf.precision import check_precision
from gf.sampling.base import COMMON_FIELDS, all_options, get_sampler, reads, sampler_names
from gf.sampling.ode import check_steps

__all__ = ["SampleSpec", "StepBudget", "steps_for_nfe", "noise_fields", "stages_of", "check_solver", "check_fields",
           "COMMON_FIELDS"]

_DEFAULTS = {"solver": "euler", "steps": 10, "guidance": 1.0, "seed": 0, "precision": "32", "noise_std": 1.0,
             "guide": None}
_GUIDE_KEY = re.compile(r"[A-Za-z0-9._-]+")


def check_solver(solver: str) -> str:
    """``solver`` when it is a registered sampler, else a ``ValueError`` listing them."""
    get_sampler(solver)
    return solver


def stages_of(solver: str) -> int | None:
    """Evaluations of the guided field per step of ``solver`` (``None``: adaptive, it chooses its own steps)."""
    return get_sampler(solver).stages


class SampleSpec:
    """One way of sampling (module docstring): ``SampleSpec(solver="sde", steps=10, guidance=2, temperature=0.5)``.

    ``steps`` is ``None`` for adaptive methods. ``guidance`` is a weight, a schedule spec string such as
    ``"interval:2.0:0.2:0.8"`` or a :class:`gf.guidance.schedules.GuidanceSchedule`
    (:func:`gf.guidance.schedules.parse_guidance`). ``guide`` is ``None`` for classifier-free guidance, or the key of
    a registered guide (its weights hash) for autoguidance, ``(1 - w) u_guide(x | y) + w u(x | y)``
    (:mod:`gf.guidance.auto`). Immutable and hashable; :meth:`replace` makes a changed copy.
    Two specs are equal when every field is (options the solver does not read included); :meth:`fields` -- what
    rows and keys hold -- leaves those out, so specs that differ only there have the same key.
    """

    __slots__ = ("_values",)

    def __init__(self, solver: str = "euler", steps: int | None = 10, guidance: Any = 1.0, seed: int = 0,
                 precision: str = "32", noise_std: float = 1.0, guide: str | None = None, **options: Any) -> None:
        declared = all_options()
        unknown = sorted(set(options) - set(declared))
        if unknown:
            raise TypeError(f"SampleSpec has no field(s) {unknown}; its fields: "
                            f"{', '.join(COMMON_FIELDS + tuple(declared))}")
        cls = get_sampler(solver)
        values: dict[str, Any] = {"solver": solver}
        values["steps"] = None if cls.stages is None else check_steps(steps, f"steps of {solver!r}")
        values["guidance"] = parse_guidance(guidance)
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        values["seed"] = int(seed)
        values["precision"] = check_precision(precision)
        try:
            nu = float(noise_std)
        except (TypeError, ValueError):
            nu = float("nan")
        if not (nu > 0 and nu != float("inf")):
            raise ValueError(f"noise_std must be a finite number > 0, got {noise_std!r}")
        values["noise_std"] = nu
        if guide is not None and not (isinstance(guide, str) and _GUIDE_KEY.fullmatch(guide)):
            raise ValueError(f"guide must be a guide's key (its weights hash: letters, digits, '.', '_', '-') or None, "
                             f"got {guide!r}")
        values["guide"] = guide
        for name, opt in declared.items():
            values[name] = opt.validate(name, options.get(name, opt.default))
        object.__setattr__(self, "_values", values)

    # --- immutable record --------------------------------------------------------------------------------------
    def __getattr__(self, name: str) -> Any:
        values = object.__getattribute__(self, "_values")
        if name in values:
            return values[name]
        opt = all_options().get(name)  # an option registered after this spec was made: its default
        if opt is not None:
            return opt.default
        raise AttributeError(f"SampleSpec has no field {name!r}")

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"SampleSpec is frozen: use spec.replace({name}=...)")

    def __reduce__(self):
        return (_rebuild, (dict(self._values),))

    def _key(self) -> tuple:
        return tuple(sorted((k, repr(v)) for k, v in self._values.items()))

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, SampleSpec) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        return "SampleSpec(" + ", ".join(f"{k}={v!r}" for k, v in self.fields().items()) + ")"

    def asdict(self) -> dict[str, Any]:
        """Every field (the common ones and every option's value)."""
        return dict(self._values)

    def replace(self, **changes: Any) -> "SampleSpec":
        """A copy with ``changes`` (validated again)."""
        known = set(COMMON_FIELDS) | set(all_options())
        unknown = sorted(set(changes) - known)
        if unknown:
            raise TypeError(f"SampleSpec has no field(s) {unknown}")
        return SampleSpec(**{**self._values, **changes})

    # --- what the sampler is ------------------------------------------------------------------------------------
    @property
    def sampler_class(self):
        """The registered class of :attr:`solver` (:mod:`gf.sampling.base`)."""
        return get_sampler(self.solver)

    def sampler(self):
        """An instance of the sampler with this spec's values of its options."""
        cls = self.sampler_class
        return cls(cls.Options(**{n: getattr(self, n) for n in reads(self.solver)}))

    @property
    def stochastic(self) -> bool:
        """Whether the sampler injects noise along the way (beyond the starting noise)."""
        cls = self.sampler_class
        return bool(cls.stochastic(cls.Options(**{n: getattr(self, n) for n in reads(self.solver)})))

    @property
    def is_path_sampler(self) -> bool:
        """Whether the solver steps with the predicted data and noise on the path (:mod:`gf.sampling.path`)."""
        return self.sampler_class.kind == "path"

    @property
    def label(self) -> float | str:
        """The guidance as a number or a schedule's spec string."""
        return guidance_label(self.guidance)

    def fields(self) -> dict[str, Any]:
        """The row fields of this spec: the common ones and the options the solver reads, less those left out of
        rows at their default (``time_grid`` ``uniform``: rows made before the field existed still match)."""
        out = {"solver": self.solver, "steps": self.steps, "guidance": self.label, "seed": self.seed,
               "precision": self.precision, "noise_std": self.noise_std}
        if self.guide is not None:  # autoguidance (gf.guidance.auto); CFG rows keep the fields they always had
            out["guide"] = self.guide
        declared = all_options()
        for name in reads(self.solver):
            value = getattr(self, name)
            if declared[name].omit_default and value == declared[name].default:
                continue
            out[name] = value
        return out

    def tag(self, guidance_only: bool = False) -> str:
        """A file or folder name for this setting (a sweep's wavs, images): the solver and steps, each option the
        solver reads (by its short name, ``T0.5``, ``grid-sway_-1``, or its name, ``ddim_eps-raw``) -- an option
        with a short name always, any other, the noise std (``nu``) and the precision (``p``) only away from their
        defaults -- then the guidance: ``sde8_T0.5_wt-sigma_w2.2``; ``guidance_only``: ``w2.2``. Numbers are exact
        (:func:`gf.labels.exact_number`), so two settings never share a name. Filesystem-safe: ``:`` becomes ``_``
        (a schedule ``interval:2:0.2:0.8`` is ``winterval_2_0.2_0.8``); a value with other unsafe characters gets
        a hash of itself."""
        import hashlib
        import re

        from gf.labels import exact_number

        def text(value) -> str:
            raw = exact_number(value) if isinstance(value, float) else str(value)
            safe = re.sub(r"[^A-Za-z0-9.+_-]", "_", raw)
            if re.search(r"[^A-Za-z0-9.+_:-]", raw):  # not only ':' replaced: keep two such values apart
                safe += "-" + hashlib.sha256(raw.encode()).hexdigest()[:8]
            return safe

        def part(tag: str, value) -> str:
            return f"{tag}{text(value)}" if isinstance(value, (int, float)) else f"{tag}-{text(value)}"

        w = f"w{text(self.label)}"
        if guidance_only:
            return w
        parts = [f"{self.solver}{self.steps if self.steps is not None else ''}"]
        fields, declared = self.fields(), all_options()
        for name in reads(self.solver):
            opt, value = declared[name], fields.get(name)
            if name not in fields or value is None or (value == opt.default and opt.short is None):
                continue  # left out of rows at its default (the uniform grid), unset (no clipping), or at its default
            parts.append(part(re.sub(r"[^A-Za-z0-9_]", "", opt.short or name), value))
        for tag, name in (("nu", "noise_std"), ("p", "precision")):
            if fields[name] != _DEFAULTS[name]:
                parts.append(part(tag, fields[name]))
        if self.guide is not None:
            parts.append(f"guide-{text(self.guide[:12])}")
        return "_".join(parts + [w])

    def describe(self) -> str:
        """A short label for progress bars: ``sde 10 steps w=2 T=0.5``."""
        parts = [self.solver] + ([f"{self.steps} steps"] if self.steps is not None else [])
        parts.append(f"w={self.label}")
        if self.guide is not None:
            parts.append(f"guide={self.guide[:8]}")
        fields, declared = self.fields(), all_options()
        for name in reads(self.solver):
            short, value = declared[name].short, fields.get(name)
            if short is not None and value is not None:
                parts.append(f"{short}={value:g}" if isinstance(value, float) else f"{short}={value}")
        return " ".join(parts)


def check_fields(values: Mapping[str, Any], who: str, solver: str = "euler") -> dict[str, Any]:
    """``values`` (SampleSpec fields a config or a caller gives: a module's ``sampling``, a callback's) checked one
    field at a time, so the error names the one at fault (``"GuidedFlowModule sampling.steps: ..."``; an unknown
    field: ``"... sampling: SampleSpec has no field(s) [...]"``). A ``None`` is left out (the caller's default holds:
    a YAML ``ddim_eps: null``) except for an option that takes ``None`` (``clip_x1``: no clipping). ``solver``
    (or ``values["solver"]``) is the sampler the other fields are checked with. Returns the fields kept."""
    declared = all_options()
    given = {k: v for k, v in dict(values).items() if v is not None or (k in declared and declared[k].nullable)}
    solver = given.get("solver", solver)
    for name in sorted(given, key=lambda k: k != "solver"):
        try:
            SampleSpec(**({"solver": solver} if name != "solver" else {}), **{name: given[name]})
        except TypeError as e:
            raise ValueError(f"{who} sampling: {e}") from None
        except ValueError as e:
            raise ValueError(f"{who} sampling.{name}: {e}") from None
    return given


def _rebuild(values: dict[str, Any]) -> SampleSpec:
    return SampleSpec(**values)


def noise_fields(specs, batch_size: int | None, device) -> dict[str, Any]:
    """The cell fields a stochastic sampler's results also depend on: its injected noise is drawn per batch (so the
    batch size matters) on the model's device (CPU and CUDA generators differ); ``{}`` when every spec is
    deterministic (their starting noise is the batch- and device-independent root stream)."""
    import torch

    if not any(getattr(s, "stochastic", False) for s in specs):
        return {}
    return {"batch_size": batch_size, "noise_device": torch.device(device).type}


@dataclass(frozen=True)
class StepBudget:
    """An NFE budget turned into steps: ``steps`` of ``solver`` use ``nfe`` evaluations; ``note`` says how the
    budget was rounded (``""`` when it was exact)."""

    solver: str
    budget: int
    steps: int
    nfe: int
    note: str = ""


def steps_for_nfe(nfe: int, solver: str) -> StepBudget:
    """The one rule from an NFE budget to steps: ``floor(nfe / stages)`` steps (at least 1), where ``stages`` is
    the solver's evaluations per step (euler 1, midpoint/heun 2, rk4 4, the path samplers 1).

    A budget that is not a multiple of the stages is rounded down (never above the budget), and ``note`` says so;
    a budget below one step is rounded up to one step, also with a note. Adaptive methods choose their own steps:
    asking them for an NFE budget is a ``ValueError``.
    """
    nfe = check_steps(nfe, "an NFE budget")
    stages = stages_of(solver)
    if stages is None:
        fixed = [n for n in sampler_names() if get_sampler(n).stages is not None]
        raise ValueError(f"{solver!r} is adaptive and chooses its own steps; an NFE budget needs a fixed-step "
                         f"sampler ({', '.join(fixed)})")
    steps = max(1, nfe // stages)
    used = steps * stages
    note = ""
    if used != nfe:
        note = (f"NFE {nfe} is not a multiple of {solver}'s {stages} evaluations per step: {steps} step"
                f"{'s' if steps != 1 else ''} = NFE {used}")
    return StepBudget(solver=solver, budget=nfe, steps=steps, nfe=used, note=note)
