"""The command-line options every ``gf evaluate --task NAME`` shares, declared once (one type and one help text
each), and the sampling specs they describe.

:func:`add_eval_arguments`: ``--ckpt --seed --device --precision --out --resume --no-progress``.
:func:`add_sampler_arguments`: ``--guidance --solver --steps|--nfe --temperature --noise-std --sde-diffusion
--time-grid --sde-norm --sde-last-step --ddim-eps --clip-x1``; lists are comma-separated and swept as a product.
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

from gf.parsing import clip_value, float_list, guidance_list, positive_int_list, solver_list, str_list
from gf.precision import SAMPLE_PRECISIONS
from gf.time_grids import parse_time_grid

__all__ = ["add_eval_arguments", "add_sampler_arguments", "sampling_specs", "check_sampler_options", "default_out",
           "run_dir"]

SDE_DIFFUSION_CHOICES = ("sigma", "sbdm", "constant")
SDE_LAST_STEP_CHOICES = ("mean", "euler", "tweedie")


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
                             "sample_precision")
    parser.add_argument("--out", default=None,
                        help=out_help or "output prefix: {out}.csv, {out}.json and figures (default: RUN/eval/TASK "
                                         "under the checkpoint's run folder)")
    if resume:
        parser.add_argument("--resume", action="store_true",
                            help="reuse the rows of {out}.json computed from the same weights (a hash of them) with "
                                 "the same settings, and compute only the other cells")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (also GF_PROGRESS=0)")


def add_sampler_arguments(parser: argparse.ArgumentParser, guidance_default: Sequence | None,
                          guidance_help: str = "", budgets: str = "steps,nfe") -> None:
    """The sampler options (module docstring). ``budgets``: which of ``--steps`` and ``--nfe`` the task takes."""
    parser.add_argument("--guidance", type=guidance_list, default=guidance_default,
                        help="comma-separated guidance weights w (w = 1: unguided; (1 - w) u(x) + w u(x|y)) and/or "
                             "schedules such as interval:2.0:0.2:0.8 (gf.schedules)" + guidance_help)
    parser.add_argument("--solver", type=solver_list, default=None,
                        help="comma-separated samplers: euler, midpoint, heun, rk4, dopri5 (adaptive), ... (ODE); "
                             "ancestral (= ddpm), ddim, sde (steps on the model's Gaussian path, any flow or DDPM); "
                             "default: the checkpoint's sample_solver")
    if "steps" in budgets:
        parser.add_argument("--steps", type=positive_int_list, default=None,
                            help="comma-separated step counts (default: the checkpoint's sample_steps)")
    if "nfe" in budgets:
        parser.add_argument("--nfe", type=positive_int_list, default=None,
                            help="comma-separated NFE budgets; steps = NFE / evaluations per step of the solver, "
                                 "rounded down (and said so) when it does not divide")
    parser.add_argument("--temperature", type=float_list, default=None,
                        help="comma-separated noise scales T of the injected noise of ancestral/ddpm/sde (1: the "
                             "exact sampler; < 1 sharpens); default: the checkpoint's sample_temperature (a DDPM's "
                             "temperature; 1 unless set)")
    parser.add_argument("--noise-std", type=float_list, default=None,
                        help="comma-separated std nu of the starting noise N(0, nu^2 I) (default 1)")
    parser.add_argument("--sde-diffusion", type=str_list, default=None,
                        help="comma-separated diffusion coefficients w(t) of the sde sampler: sigma (norm sigma_t, "
                             "SiT's), sbdm (DDPM's reverse SDE), constant (default sigma)")
    parser.add_argument("--time-grid", type=str_list, default=None,
                        help="comma-separated time grids of fixed-step solvers and path samplers: uniform (the "
                             "paper's), sway:S (F5-TTS's sway sampling, -1 <= S <= 1) or snr-cosine:T (a T-step cosine "
                             "DDPM's knots at equal SNR on the model's path; gf.time_grids); default: "
                             "the checkpoint's sample_time_grid")
    parser.add_argument("--sde-norm", type=float, default=None, help="scale of the sde's diffusion coefficient (1)")
    parser.add_argument("--sde-last-step", choices=SDE_LAST_STEP_CHOICES, default=None,
                        help="the sde's deterministic last step: mean (drift only, SiT's), euler (the ODE's) or "
                             "tweedie (x1_hat); default mean")
    parser.add_argument("--ddim-eps", choices=("raw", "from_x1"), default=None,
                        help="ddim/sde with clip-x1: the eps a step keeps (raw: the net's, as diffusers; from_x1: "
                             "re-derived from the clipped x1_hat, as ADM); default: the checkpoint's")
    parser.add_argument("--clip-x1", type=clip_value, default=None,
                        help="ancestral/ddpm/ddim/sde: clip x1_hat to [-C, C], or 'none'; default: the checkpoint's")


def _steps_of(args, solver: str) -> list[tuple[int | None, str]]:
    from gf.evaluation.spec import steps_for_nfe
    from gf.stochastic import stages_of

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


#: option -> the spec field it sets; an option no chosen solver reads is an error (never silently dropped)
READ_OPTIONS = (("--temperature", "temperature"), ("--sde-diffusion", "sde_diffusion"), ("--sde-norm", "sde_norm"),
                ("--sde-last-step", "sde_last_step"), ("--clip-x1", "clip_x1"), ("--ddim-eps", "ddim_eps"),
                ("--time-grid", "time_grid"))


def check_sampler_options(args: argparse.Namespace, solvers: Sequence[str]) -> None:
    """Refuse options that none of ``solvers`` reads, ``--steps`` with ``--nfe``, and empty lists."""
    from gf.evaluation.spec import SOLVER_FIELDS
    from gf.stochastic import check_solver

    for s in solvers:
        check_solver(s)
    if getattr(args, "steps", None) is not None and getattr(args, "nfe", None) is not None:
        raise ValueError("give at most one of --steps and --nfe")
    from gf.stochastic import stages_of

    if getattr(args, "steps", None) and all(stages_of(s) is None for s in solvers):
        raise ValueError(f"--steps: --solver {','.join(solvers)} is adaptive and chooses its own steps (atol/rtol)")
    for option in ("steps", "nfe", "temperature", "noise_std", "sde_diffusion", "time_grid", "solver"):
        if getattr(args, option, None) == []:
            raise ValueError(f"--{option.replace('_', '-')} names no value")
    reads = {f for s in solvers for f in SOLVER_FIELDS[s]}
    for option, field in READ_OPTIONS:
        given = getattr(args, option[2:].replace("-", "_"), None)
        if given is not None and field not in reads:
            users = sorted(s for s, fields in SOLVER_FIELDS.items() if field in fields)
            raise ValueError(f"{option} is read by the {', '.join(users)} sampler(s), not by --solver "
                             f"{','.join(solvers)}")
    for d in getattr(args, "sde_diffusion", None) or []:
        if d not in SDE_DIFFUSION_CHOICES:
            raise ValueError(f"--sde-diffusion {d!r}: choose from {', '.join(SDE_DIFFUSION_CHOICES)}")
    for g in getattr(args, "time_grid", None) or []:
        try:
            parse_time_grid(g)
        except ValueError as e:
            raise ValueError(f"--time-grid: {e}") from None


def sampling_specs(args: argparse.Namespace, module, announce: bool = True, check: bool = True) -> list:
    """The specs the sampler options describe, from ``module.default_spec()`` (guidance left at the default: tasks
    sweep ``--guidance`` themselves), in the order solver x steps x noise std x temperature x SDE diffusion x time
    grid.

    A rounded NFE budget is said once on stderr (``announce``). With ``check`` (the default; a caller that checked
    the options for several checkpoints at once passes ``False``), :func:`check_sampler_options` refuses an option
    that no chosen solver reads, and ``--steps`` with ``--nfe``.
    """
    from gf.evaluation.spec import SOLVER_FIELDS

    base = module.default_spec().replace(seed=args.seed)
    if getattr(args, "precision", None) is not None:
        base = base.replace(precision=args.precision)
    overrides: dict[str, Any] = {}
    if getattr(args, "ddim_eps", None) is not None:
        overrides["ddim_eps"] = args.ddim_eps
    if getattr(args, "clip_x1", None) is not None:
        overrides["clip_x1"] = None if args.clip_x1 == "none" else float(args.clip_x1)
    if getattr(args, "sde_norm", None) is not None:
        overrides["sde_norm"] = args.sde_norm
    if getattr(args, "sde_last_step", None) is not None:
        overrides["sde_last_step"] = args.sde_last_step
    base = base.replace(**overrides)
    solvers = args.solver or [module.sample_solver]
    if check:
        check_sampler_options(args, solvers)
    specs, said = [], set()
    for solver in solvers:
        fields = SOLVER_FIELDS[solver]
        temps = (args.temperature or [None]) if "temperature" in fields else [None]
        diffusions = (args.sde_diffusion or [None]) if "sde_diffusion" in fields else [None]
        grids = (getattr(args, "time_grid", None) or [None]) if "time_grid" in fields else [None]
        for (steps, note), nu, temp, diff, grid in itertools.product(_steps_of(args, solver), args.noise_std or [None],
                                                                      temps, diffusions, grids):
            if note and announce and note not in said:
                said.add(note)
                print(f"gf evaluate: {note}", file=sys.stderr)
            change: dict[str, Any] = {"solver": solver, "steps": steps if steps is not None else module.sample_steps}
            for name, value in (("noise_std", nu), ("temperature", temp), ("sde_diffusion", diff), ("time_grid", grid)):
                if value is not None:
                    change[name] = value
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
