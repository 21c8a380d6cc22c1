"""The command-line options every ``gf evaluate --task NAME`` shares, declared once (one type and one help text
each), and the sampling specs they describe.

:func:`add_eval_arguments`: ``--ckpt --seed --device --precision --out --resume --no-progress``.
:func:`add_sampler_arguments`: ``--guidance --solver --steps|--nfe --noise-std`` and one option per sampler option of
the registry (:mod:`gf.sampling.base`: ``--temperature --clip-x1 --ddim-eps --sde-diffusion --sde-norm
--sde-last-step --atol --rtol --time-grid``, and any a registered sampler adds); lists are comma-separated and
swept as a product.
:func:`sampling_specs` turns them into :class:`~gf.evaluation.SampleSpec` s from a module's defaults, and
:func:`default_out` says where outputs go when ``--out`` is not given: under the checkpoint's run
(``RUN/eval/TASK``), never into the repository's ``results/``.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any, Sequence

from gf.parsing import float_list, guidance_list, positive_int_list, solver_list
from gf.precision import SAMPLE_PRECISIONS
from gf.sampling import all_options, check_solver, readers, reads, sampler_names, stages_of, steps_for_nfe

__all__ = ["add_eval_arguments", "add_sampler_arguments", "sampling_specs", "check_sampler_options", "default_out",
           "run_dir"]


def add_eval_arguments(parser: argparse.ArgumentParser, several_checkpoints: bool = False, out_help: str | None = None,
                       resume: bool = True) -> None:
    """The options of every evaluation: checkpoint, seed, device, precision, output prefix, resume, progress
    (``resume=False``: a command that makes samples rather than a table has neither ``--resume`` nor a table's
    ``--out``, whose help ``out_help`` replaces)."""
    parser.add_argument("--ckpt", required=True,
                        help="checkpoint written by gf fit, or its run / checkpoints folder (the newest last*.ckpt)"
                             + ("; comma-separated for several (one per method)" if several_checkpoints else ""))
    parser.add_argument("--seed", type=int, default=0,
                        help="base seed of every random stream of the evaluation: the starting noise (sample i has "
                             "the same noise whatever the batch size or ranks), samplers' injected noise, episodes "
                             "(gf.seeds; default 0)")
    parser.add_argument("--device", default=None,
                        help="torch device (default: this rank's CUDA device when there is one, else the CPU)")
    parser.add_argument("--precision", choices=SAMPLE_PRECISIONS, default=None,
                        help="the network's precision while sampling: 32, or bf16 autocast (the solver stays fp32; "
                             "bf16 is fast only where the CPU has native bf16); default: the checkpoint's "
                             "sampling.precision")
    parser.add_argument("--out", default=None,
                        help=out_help or "output prefix: {out}.csv, {out}.json and figures (default: RUN/eval/TASK "
                                         "under the checkpoint's run folder)")
    if resume:
        parser.add_argument("--resume", action="store_true",
                            help="reuse the rows of {out}.json computed from the same weights (a hash of them) with "
                                 "the same settings by the same code (code_sha), and compute only the other cells")
        parser.add_argument("--reuse-other-code", action="store_true",
                            help="with --resume, also reuse rows that other code computed (another code_sha: a "
                                 "hash of the gf, tasks and datamodules source), marked other_code in the table")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (also GF_PROGRESS=0)")


def add_sampler_arguments(parser: argparse.ArgumentParser, guidance_default: Sequence | None,
                          guidance_help: str = "", budgets: str = "steps,nfe") -> None:
    """The sampler options (module docstring): the common ``--guidance --solver --steps|--nfe --noise-std`` and one
    option per sampler option of the registry (:mod:`gf.sampling.base`), with its type, choices and help.
    ``budgets``: which of ``--steps`` and ``--nfe`` the task takes."""
    parser.add_argument("--guidance", type=guidance_list, default=guidance_default,
                        help="comma-separated guidance weights w (w = 1: unguided; (1 - w) u(x) + w u(x|y)) and/or "
                             "schedules such as interval:2.0:0.2:0.8 (gf.guidance.schedules)" + guidance_help)
    parser.add_argument("--solver", type=solver_list, default=None,
                        help="comma-separated samplers (gf samplers lists them): "
                             + ", ".join(sampler_names()) + "; default: the checkpoint's sampling.solver")
    if "steps" in budgets:
        parser.add_argument("--steps", type=positive_int_list, default=None,
                            help="comma-separated step counts (default: the checkpoint's sampling.steps)")
    if "nfe" in budgets:
        parser.add_argument("--nfe", type=positive_int_list, default=None,
                            help="comma-separated NFE budgets; steps = NFE / evaluations per step of the solver, "
                                 "rounded down (and said so) when it does not divide")
    parser.add_argument("--noise-std", type=float_list, default=None,
                        help="comma-separated std nu of the starting noise N(0, nu^2 I) (default 1)")
    parser.add_argument("--guide-ckpt", default=None, metavar="PATH",
                        help="autoguidance: guide with this checkpoint (an earlier step, a smaller net, a shorter EMA "
                             "of the same model) instead of the null condition, (1 - w) u_guide(x|y) + w u(x|y) "
                             "(gf.guidance.auto); it must share the model's class, output, path, data shape and "
                             "condition; rows are keyed on its weights hash")
    for name, opt in all_options().items():
        default = "none" if opt.default is None else opt.default
        parser.add_argument(_flag(name), dest=name, type=_option_parser(name, opt), default=None,
                            metavar=_metavar(opt),
                            help=("comma-separated " if opt.sweep else "") + opt.help
                            + f" (read by {', '.join(readers(name))}; default: the checkpoint's sampling.{name}, "
                              f"else {default})")


#: what a nullable option's ``none`` parses to (not ``None``, which means "not given")
NULL = type("Null", (), {"__repr__": lambda self: "none"})()


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _metavar(opt) -> str | None:
    if opt.choices is None:
        return None
    return ("{" + ",".join(map(str, opt.choices)) + "}") + (",..." if opt.sweep else "")


def _option_parser(name: str, opt):
    """The argparse ``type`` of option ``name``: one value, or a comma-separated list when it is swept."""

    def one(text: str):
        text = text.strip()
        if opt.nullable and text.lower() == "none":
            return NULL
        value = text if opt.type is str else _number(text, opt.type)
        try:
            return opt.validate(name, value)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    def parse(text: str):
        if not opt.sweep:
            return one(text)
        values = [one(v) for v in text.split(",") if v.strip()]
        if not values:
            raise argparse.ArgumentTypeError(f"{_flag(name)} names no value")
        return values

    parse.__name__ = name  # argparse's "invalid <name> value" message
    return parse


def _number(text: str, kind: type):
    try:  # an integer option gets the number as written: Option.validate refuses 2.5 (never truncated)
        return float(text) if kind is int else kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got "
                                         f"{text!r}") from None


def _steps_of(args, solver: str) -> list[tuple[int | None, str]]:
    nfe = getattr(args, "nfe", None)
    if stages_of(solver) is None:  # adaptive: its own steps; an NFE budget is refused (steps_for_nfe says why)
        if nfe:
            try:
                steps_for_nfe(nfe[0], solver)
            except ValueError as e:
                raise ValueError(f"--nfe: {e}") from None
        return [(None, "")]
    if nfe:
        out = []
        for n in nfe:
            b = steps_for_nfe(n, solver)
            out.append((b.steps, b.note))
        return out
    steps = getattr(args, "steps", None)
    return [(s, "") for s in steps] if steps else [(None, "")]


def _given(args: argparse.Namespace) -> dict[str, Any]:
    """The sampler options given on the command line (``name -> value or list``; ``none`` as ``None``)."""
    out = {}
    for name in all_options():
        value = getattr(args, name, None)
        if value is None:
            continue
        out[name] = [None if v is NULL else v for v in value] if isinstance(value, list) else (
            None if value is NULL else value)
    return out


def check_sampler_options(args: argparse.Namespace, solvers: Sequence[str]) -> None:
    """Refuse options that none of ``solvers`` reads, ``--steps`` with ``--nfe``, and empty lists."""
    for s in solvers:
        check_solver(s)
    if getattr(args, "steps", None) is not None and getattr(args, "nfe", None) is not None:
        raise ValueError("give at most one of --steps and --nfe")
    if getattr(args, "steps", None) and all(stages_of(s) is None for s in solvers):
        raise ValueError(f"--steps: --solver {','.join(solvers)} is adaptive and chooses its own steps (atol/rtol)")
    for option in ("steps", "nfe", "noise_std", "solver"):
        if getattr(args, option, None) == []:
            raise ValueError(f"--{option.replace('_', '-')} names no value")
    read = {n for s in solvers for n in reads(s)}
    for name, value in _given(args).items():
        if value == []:
            raise ValueError(f"{_flag(name)} names no value")
        if name not in read:
            raise ValueError(f"{_flag(name)} is read by the {', '.join(readers(name))} sampler(s), not by --solver "
                             f"{','.join(solvers)}")
        for v in value if isinstance(value, list) else [value]:
            try:
                all_options()[name].validate(name, v)
            except ValueError as e:
                raise ValueError(f"{_flag(name)}: {e}") from None


def sampling_specs(args: argparse.Namespace, module, announce: bool = True, check: bool = True) -> list:
    """The specs the sampler options describe, from ``module.default_spec()`` (guidance left at the default: tasks
    sweep ``--guidance`` themselves), in the order solver x steps x noise std x each swept option the solver reads
    (in the registry's order: temperature, SDE diffusion, time grid, ...).

    A rounded NFE budget is said once on stderr (``announce``). With ``check`` (the default; a caller that checked
    the options for several checkpoints at once passes ``False``), :func:`check_sampler_options` refuses an option
    that no chosen solver reads, and ``--steps`` with ``--nfe``.
    """
    base = module.default_spec().replace(seed=args.seed)
    if getattr(args, "guide_ckpt", None):
        from gf.evaluation.guides import load_guide

        base = base.replace(guide=load_guide(args.guide_ckpt, module))
    if getattr(args, "precision", None) is not None:
        base = base.replace(precision=args.precision)
    given = _given(args)
    declared = all_options()
    base = base.replace(**{n: v for n, v in given.items() if not declared[n].sweep})
    solvers = args.solver or [module.default_spec().solver]
    if check:
        check_sampler_options(args, solvers)
    specs, said = [], set()
    for solver in solvers:
        swept = [n for n in reads(solver) if declared[n].sweep and n in given]
        lists = [given[n] for n in swept]
        for (steps, note), nu, *values in itertools.product(_steps_of(args, solver), args.noise_std or [None],
                                                             *lists):
            if note and announce and note not in said:
                said.add(note)
                print(f"gf evaluate: {note}", file=sys.stderr)
            change: dict[str, Any] = {"solver": solver, "steps": steps if steps is not None else module._fixed_steps}
            if nu is not None:
                change["noise_std"] = nu
            change.update(zip(swept, values))
            specs.append(module.resolve_spec(base.replace(**change)))  # precision auto: for the module's device
    return specs


def run_dir(ckpt: str | Path) -> Path:
    """The run folder of a checkpoint: ``RUN`` for ``RUN/checkpoints/x.ckpt``, else the checkpoint's folder."""
    p = Path(ckpt)
    folder = p if p.is_dir() else p.parent
    return folder.parent if folder.name == "checkpoints" else folder


def default_out(ckpt: str | Path, task: str, out: str | None = None) -> Path:
    """``out`` when given, else ``RUN/eval/TASK`` (:func:`run_dir`)."""
    return Path(out) if out else run_dir(ckpt) / "eval" / task
