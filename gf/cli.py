"""The ``gf`` command.

* ``gf fit|validate|test|predict -c CONFIG [--key value ...]``: LightningCLI. Configs are parsed in
  jsonargparse's ``omegaconf+`` mode: ``${...}`` interpolations (relative keys such as
  ``${.....data.init_args.num_components}``) are resolved *after* command-line overrides, so an
  override of the referenced key reaches every place that uses it. The model and data are given by
  ``class_path`` (any :class:`gf.module.GuidedFlowModule` subclass, any ``LightningDataModule``).
  A misspelled key is an error that names it. The resolved config is saved to the run's log
  directory, never over the config file.
* ``gf sample --ckpt CKPT``: samples for several guidance weights -> a ``.pt``/``.npz`` file and a PNG;
  ``gf sample --task NAME ...`` runs a task's own sampler (``--task tts --text "..." --out out.wav``).
* ``gf evaluate --task NAME ...``: runs a task plugin (:mod:`gf.tasks`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Sequence

from lightning.pytorch import LightningDataModule
from lightning.pytorch.cli import LightningCLI

from gf.module import GuidedFlowModule
from gf.parsing import guidance_list, int_list

__all__ = ["GFCLI", "main", "sample_main", "evaluate_main"]


class GFCLI(LightningCLI):
    """LightningCLI with subclass mode for model and data and omegaconf interpolation."""

    def __init__(self, args: Sequence[str] | None = None, **kwargs) -> None:
        parser_kwargs = kwargs.pop("parser_kwargs", {})
        parser_kwargs.setdefault("parser_mode", "omegaconf+")
        super().__init__(
            GuidedFlowModule,
            LightningDataModule,
            subclass_mode_model=True,
            subclass_mode_data=True,
            auto_configure_optimizers=False,  # the module takes its optimizer factory as an argument
            parser_kwargs=parser_kwargs,
            save_config_kwargs={"overwrite": True},
            args=args,
            **kwargs,
        )


def sample_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gf sample", description="Sample a checkpoint at several guidance weights.")
    p.add_argument("--ckpt", required=True, help="checkpoint written by gf fit, or its directory (newest last*.ckpt)")
    p.add_argument("--guidance", type=guidance_list, default=[1.0, 2.0, 3.0, 4.0],
                   help="comma-separated guidance weights w (w=1: unguided; default 1,2,3,4) or schedules "
                        "(interval:W:T_LO:T_HI guides only for t in [T_LO, T_HI]; linear:W0:W1 ramps; see gf.schedules)")
    p.add_argument("--steps", type=int, default=None, help="solver steps (default: the module's sample_steps)")
    p.add_argument("--solver", default=None, help="euler|midpoint|heun|rk4|dopri5|... (diffusion: also ddpm|ddim)")
    p.add_argument("--num-samples", type=int, default=1000, help="samples per condition value (default 1000)")
    p.add_argument("--cond", type=int_list, default=None,
                   help="class labels to sample (default: every class of a class-conditional net)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-std", type=float, default=1.0, help="std of the starting noise (low temperature < 1)")
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    p.add_argument("--out", default=None, help="samples file, .pt or .npz (default: next to the checkpoint)")
    p.add_argument("--png", default=None, help="figure path (default: the samples file with .png)")
    return p


def _task_for(prog: str, argv: Sequence[str]):
    """``(task class, remaining argv)`` when ``argv`` names ``--task``, else ``(None, argv)``."""
    from gf.tasks import get_task

    pre = argparse.ArgumentParser(prog=prog, add_help=False)
    pre.add_argument("--task", default=None)
    known, rest = pre.parse_known_args(argv)
    if known.task is None:
        return None, list(argv)
    try:
        return get_task(known.task), rest
    except KeyError as e:
        sys.exit(f"{prog}: {e.args[0]}")


def _run_task(prog: str, task_cls, fn, args):
    try:
        return fn(args)
    except (ValueError, KeyError, FileNotFoundError, ImportError) as e:
        if os.environ.get("GF_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        sys.exit(f"{prog} --task {task_cls.name}: {msg}  (GF_DEBUG=1 shows the traceback)")


def sample_main(argv: Sequence[str]) -> dict:
    task_cls, rest = _task_for("gf sample", argv)
    if task_cls is not None:  # a task's own sampler, e.g. gf sample --task tts --text "..."
        if not task_cls.has_sample():
            sys.exit(f"gf sample: task {task_cls.name!r} has no sampler of its own; use gf sample --ckpt CKPT")
        parser = argparse.ArgumentParser(prog=f"gf sample --task {task_cls.name}", description=task_cls.description)
        task_cls.add_sample_arguments(parser)
        return _run_task("gf sample", task_cls, task_cls().sample, parser.parse_args(rest))
    import torch

    from gf.plotting import plot_samples
    from gf.sampling import class_conditions, load_module, resolve_checkpoint, sample_sweep, save_samples

    args = sample_parser().parse_args(argv)
    ckpt = resolve_checkpoint(args.ckpt)
    module = load_module(ckpt, device=args.device)
    labels = args.cond
    if labels is None:
        n_cls = class_conditions(module)
        labels = list(range(n_cls)) if n_cls is not None else None
    cond = torch.tensor(labels).repeat_interleave(args.num_samples) if labels is not None else None
    result = sample_sweep(
        module, args.guidance, cond, num_samples=args.num_samples, steps=args.steps, solver=args.solver,
        seed=args.seed, noise_std=args.noise_std, batch_size=args.batch_size, progress="gf sample",
    )
    result.meta["checkpoint"] = str(ckpt)
    out = Path(args.out) if args.out else ckpt.with_name(ckpt.stem + "_samples.pt")
    save_samples(result, out)
    png = Path(args.png) if args.png else out.with_suffix(".png")
    title = f"{type(module).__name__}, {result.meta['solver']} {result.meta['steps']} steps"
    plot_samples(result.samples, result.guidance, result.cond, png, nfe=result.nfe, title=title)
    summary = {"samples": str(out), "png": str(png), "guidance": result.guidance, "nfe": result.nfe, **result.meta}
    print(json.dumps(summary))
    return summary


def evaluate_main(argv: Sequence[str]):
    from gf.tasks import known_tasks

    task_cls, rest = _task_for("gf evaluate", argv)
    if task_cls is None:
        names = ", ".join(known_tasks()) or "(none installed)"
        sys.exit(f"gf evaluate: --task is required; known tasks: {names}")
    parser = argparse.ArgumentParser(prog=f"gf evaluate --task {task_cls.name}", description=task_cls.description)
    task_cls.add_arguments(parser)
    return _run_task("gf evaluate", task_cls, task_cls().run, parser.parse_args(rest))


USAGE = """usage: gf {{fit,validate,test,predict,sample,evaluate}} ...

  gf fit -c CONFIG [--key value ...]      train (LightningCLI; also validate, test, predict)
  gf sample --ckpt CKPT [--guidance ...]  samples at several guidance weights -> .pt/.npz + PNG
  gf sample --task NAME [...]             a task's own sampler (tts: --text "..." -> out.wav)
  gf evaluate --task NAME [...]           run a task's evaluation (known: {tasks})

  gf fit --help, gf sample --help, gf evaluate --task NAME --help for the options."""


def _set_threads() -> None:
    """``GF_NUM_THREADS`` sets torch's intra-op threads of this process (and of DDP ranks, which inherit it).

    On a small CPU machine two busy processes with 2 threads each run slower than with 1 thread each.
    """
    value = os.environ.get("GF_NUM_THREADS")
    if value:
        import torch

        try:
            torch.set_num_threads(int(value))
        except ValueError:
            sys.exit(f"gf: GF_NUM_THREADS must be a positive integer, got {value!r}")


def main(argv: Sequence[str] | None = None) -> None:
    _set_threads()
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        from gf.tasks import known_tasks

        print(USAGE.format(tasks=", ".join(known_tasks()) or "none installed"))
        sys.exit(0 if args else 2)
    if args[0] == "sample":
        sample_main(args[1:])
    elif args and args[0] == "evaluate":
        evaluate_main(args[1:])
    else:
        GFCLI(args=None if argv is None else args)


if __name__ == "__main__":
    main()
