"""The ``gf`` command.

* ``gf fit|validate|test|predict -c CONFIG [--key value ...]``: LightningCLI. Configs are parsed in
  jsonargparse's ``omegaconf+`` mode: ``${...}`` interpolations (relative keys such as
  ``${.....data.init_args.num_components}``) are resolved *after* command-line overrides, so an
  override of the referenced key reaches every place that uses it. The model and data are given by
  ``class_path`` (any :class:`gf.module.GuidedFlowModule` subclass, any ``LightningDataModule``).
  The resolved config is saved to the run's log directory, never over the config file.
  ``--model.class_path X`` keeps the config's init_args that ``X`` takes (:mod:`gf.class_path_override`).
* ``gf sample --ckpt CKPT``: samples for several guidance weights -> a ``.pt``/``.npz`` file and a PNG;
  ``gf sample --task NAME ...`` runs a task's own sampler (``--task tts --text "..." --out out.wav``).
* ``gf evaluate --task NAME ...``: runs a task plugin (:mod:`gf.tasks`).

``gf sample`` and ``gf evaluate`` also run under ``torchrun --nproc_per_node W -m gf.cli ...``: the sampling
batches (rollout chunks, utterance batches) are split across the ranks and gathered on rank 0, which computes the
metrics and writes the outputs; the results equal one process's (:mod:`gf.distributed`).

Every input error of every subcommand is one line on stderr, ``gf <cmd>: <message>  (GF_DEBUG=1 shows the
traceback)`` (:mod:`gf.errors`): a misspelled key names itself, where it was given and the keys accepted
(:mod:`gf.config_errors`); a trainer config that needs GPUs or nodes this machine lacks says what it wants and the
overrides that run it here (:mod:`gf.hardware`); bad option values, data files and checkpoints name the option or
file and what was expected.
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

from gf.checkpoint import TRUST_ENV, TRUST_FLAG, read_checkpoint
from gf.checkpoint_io import with_atomic_checkpoint_io
from gf.class_path_override import rewrite_class_path_overrides
from gf.config_errors import GFArgumentParser, config_files, instantiation_error
from gf.distributed import distributed_context
from gf.errors import reporting_errors
from gf.hardware import check_hardware
from gf.module import GuidedFlowModule
from gf.parsing import OneLineArgumentParser, int_list, positive_int
from gf.trainer import GFTrainer

__all__ = ["GFCLI", "main", "sample_main", "evaluate_main", "sample_parser", "evaluate_parser", "task_sample_parser"]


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
            parser_class=kwargs.pop("parser_class", GFArgumentParser),  # one-line config errors
            trainer_class=kwargs.pop("trainer_class", GFTrainer),  # precision: auto
            args=args,
            **kwargs,
        )

    def parse_arguments(self, parser, args) -> None:
        """Parse, after :func:`gf.class_path_override.rewrite_class_path_overrides` (``--model.class_path X``
        keeps the config's init_args that ``X`` takes, the net included)."""
        if args is not None and not isinstance(args, (list, tuple)):
            return super().parse_arguments(parser, args)
        argv = list(sys.argv[1:] if args is None else args)
        prog = f"gf {argv[0]}" if argv and not argv[0].startswith("-") else "gf"
        argv = rewrite_class_path_overrides(argv, {"model": GuidedFlowModule, "data": LightningDataModule}, prog)
        self.config = parser.parse_args(argv)
        self._check_hardware(argv)

    def instantiate_classes(self) -> None:
        """Build the model, data and Trainer; a constructor's own error (``std must be > 0``) comes out in one line
        naming the section and class, not inside jsonargparse's tree of union alternatives."""
        try:
            super().instantiate_classes()
        except (ValueError, TypeError) as e:
            config = self.config.get(self.subcommand) if self.subcommand else self.config
            sections = {k: str((config.get(k) or {}).get("class_path")) for k in ("model", "data")}
            err = instantiation_error(e, sections)
            if err is None:
                raise
            raise err from e

    def _check_hardware(self, argv: list[str]) -> None:
        """:func:`gf.hardware.check_hardware`: the machine against the trainer config, right after parsing (before
        seeding and before the model, data and Trainer are built)."""
        subcommand = self.config.get("subcommand")
        config = self.config.get(subcommand) if subcommand else self.config
        check_hardware(config, subcommand or "fit", [str(p) for p in config_files(argv)])

    def _parse_ckpt_path(self) -> None:
        """Check a ``--ckpt_path`` file up front with :func:`gf.checkpoint.read_checkpoint` (safe loading, one-line
        errors), and build the model that the config and command line describe.

        LightningCLI would instead merge the checkpoint's hyper-parameters over the config, silently dropping
        command-line overrides of the model (and only for an explicit file, not for ``--ckpt_path last``). Here a
        checkpoint that does not fit the configured model is refused with the keys and shapes that differ
        (``GuidedFlowModule.on_load_checkpoint``), however it was named.
        """
        if not self.config.get("subcommand"):
            return
        ckpt_path = self.config[self.config.subcommand].get("ckpt_path")
        if ckpt_path and Path(ckpt_path).exists():
            read_checkpoint(ckpt_path, map_location="cpu", mmap=True)

    def _run_subcommand(self, subcommand: str) -> None:
        """Run ``fit`` / ``validate`` / ...; a run that fails before its first optimizer step removes the folders it
        made that hold nothing of use: the loggers' new version folders (an empty event file, the saved config) and
        the new, then empty, folders above them up to the run folder's first new ancestor."""
        root = Path(self.trainer.default_root_dir).resolve()
        first_new = next((p for p in [*reversed(root.parents), root] if not p.exists()), None)
        new_logs = []
        for logger in self.trainer.loggers:
            log_dir = getattr(logger, "log_dir", None)  # the next version's folder, not made yet
            if log_dir and not Path(log_dir).exists():
                new_logs.append(Path(log_dir).resolve())
        try:
            return super()._run_subcommand(subcommand)
        except BaseException:
            if getattr(self.trainer, "global_step", 1) == 0:
                try:
                    _remove_empty_new(new_logs, root, first_new)
                except OSError:  # never hide the run's own error behind one of the clean-up
                    pass
            raise

    def instantiate_trainer(self, **kwargs):
        """The trainer, with :class:`gf.checkpoint_io.AtomicCheckpointIO` (atomic saves, safe loads) unless the
        config gives a CheckpointIO plugin (or a strategy object with one) of its own."""
        config = self._get(self.config_init, "trainer", default={}) or {}
        kwargs["plugins"] = with_atomic_checkpoint_io(kwargs.get("plugins", config.get("plugins")),
                                                      kwargs.get("strategy", config.get("strategy")))
        return super().instantiate_trainer(**kwargs)


def _remove_empty_new(log_dirs: list[Path], root: Path, first_new: Path | None) -> None:
    """Remove a failed run's new log folders when they hold only TensorBoard event files and the saved config (never
    a checkpoint or anything else), then the folders above them that this run made and left empty."""
    useless = ("events.out.tfevents.", "config.yaml", "hparams.yaml")
    for log_dir in log_dirs:
        if not log_dir.is_dir():
            continue
        files = [p for p in log_dir.rglob("*") if p.is_file()]
        if any(not p.name.startswith(useless) for p in files):
            continue
        for p in files:
            p.unlink()
        for d in sorted((p for p in log_dir.rglob("*") if p.is_dir()), key=lambda q: len(q.parts), reverse=True):
            d.rmdir()
        log_dir.rmdir()
        d = log_dir.parent
        while d != root.parent and d.is_dir() and not any(d.iterdir()) and (root in d.parents or d == root):
            d.rmdir()
            d = d.parent
    if first_new is not None:  # the run folder and the folders above it that the run made, when left empty
        d = root
        while True:
            if d.is_dir():
                if any(d.iterdir()):
                    break
                d.rmdir()
            if d == first_new or d.parent == d:
                break
            d = d.parent


def sample_parser() -> argparse.ArgumentParser:
    from gf.evaluation.arguments import add_eval_arguments, add_sampler_arguments

    p = OneLineArgumentParser(
        prog="gf sample", description="Sample a checkpoint at several guidance weights (a .pt/.npz file and a PNG). "
        "gf sample --task NAME --help shows a task's own sampler (tts: --text \"...\" -> a wav).")
    add_eval_arguments(p, resume=False, out_help="samples file, .pt or .npz (default: next to the checkpoint)")
    add_sampler_arguments(p, guidance_default=[1.0, 2.0, 3.0, 4.0], guidance_help="; default 1,2,3,4")
    p.add_argument("--num-samples", type=positive_int, default=1000, help="samples per condition value (default 1000)")
    p.add_argument("--cond", type=int_list, default=None,
                   help="comma-separated class labels to sample (default: every class of a class-conditional net)")
    p.add_argument("--batch-size", type=positive_int, default=1024)
    p.add_argument("--png", default=None, help="figure path (default: the samples file with .png)")
    p.add_argument(TRUST_FLAG, action="store_true",
                   help="load a checkpoint that holds arbitrary pickled Python objects (torch.load "
                        "weights_only=False; it can run code): only for files you trust. Every gf command takes it")
    return p


def _task_for(prog: str, argv: Sequence[str]):
    """``(task class, remaining argv)`` when ``argv`` names ``--task``, else ``(None, argv)``."""
    from gf.tasks import get_task

    pre = argparse.ArgumentParser(prog=prog, add_help=False)
    pre.add_argument("--task", default=None)
    known, rest = pre.parse_known_args(argv)
    if known.task is None:
        return None, list(argv)
    with reporting_errors(prog):  # an unknown name, or a module:Class that does not import
        try:
            return get_task(known.task), rest
        except AttributeError as e:
            raise ImportError(f"--task {known.task}: {e}") from e


def _in_distributed_context(fn):
    """``fn`` run inside :func:`gf.distributed.distributed_context`: under ``torchrun`` every rank runs the same
    task command, the task splits its work with :func:`gf.distributed.current` and rank 0 writes the outputs."""

    def run(args):
        with distributed_context():
            return fn(args)

    return run


def _run_task(prog: str, task_cls, fn, args):
    """``fn(args)``; an input error is one line ``gf evaluate --task NAME: ...`` (:func:`gf.errors.reporting_errors`)."""
    with reporting_errors(f"{prog} --task {task_cls.name}"):
        return fn(args)


def sample_main(argv: Sequence[str]) -> dict:
    task_cls, rest = _task_for("gf sample", argv)
    if task_cls is not None:  # a task's own sampler, e.g. gf sample --task tts --text "..."
        if not task_cls.has_sample():
            sys.exit(f"gf sample: task {task_cls.name!r} has no sampler of its own; use gf sample --ckpt CKPT")
        parser = task_sample_parser(task_cls)
        return _run_task("gf sample", task_cls, _in_distributed_context(task_cls().sample), parser.parse_args(rest))
    args = sample_parser().parse_args(argv)
    with distributed_context() as ctx:  # under torchrun: the batches split across ranks, rank 0 writes
        return _sample_checkpoint(args, ctx)


def _sample_checkpoint(args: argparse.Namespace, ctx) -> dict:
    import torch

    from gf.evaluation.arguments import sampling_specs
    from gf.plotting import plot_samples
    from gf.evaluation.sweep import class_conditions, load_module, resolve_checkpoint, sample_sweep, save_samples

    if args.out and Path(args.out).suffix not in (".pt", ".npz"):  # before minutes of sampling, not after
        raise ValueError(f"--out {args.out}: the samples file must end in .pt or .npz")
    ckpt = resolve_checkpoint(args.ckpt)
    module = load_module(ckpt, device=ctx.resolve_device(args.device), trust=args.trust_checkpoint or None)
    specs = sampling_specs(args, module, announce=ctx.is_main)
    if len(specs) != 1:
        raise ValueError(f"gf sample takes one sampler setting (one --solver, --steps/--nfe, --temperature, "
                         f"--noise-std); these give {len(specs)}: sweep them with gf evaluate --task NAME")
    labels = args.cond
    if labels is None:
        n_cls = class_conditions(module)
        labels = list(range(n_cls)) if n_cls is not None else None
    if labels is None:
        _check_unconditional(module, ckpt, args.guidance)
    cond = torch.tensor(labels).repeat_interleave(args.num_samples) if labels is not None else None
    result = sample_sweep(module, args.guidance, cond, num_samples=args.num_samples, spec=specs[0],
                          batch_size=args.batch_size, progress="gf sample", dist=ctx)
    if result is None:  # not rank 0: rank 0 has every batch and writes the files
        return {}
    result.meta["checkpoint"] = str(ckpt)
    out = Path(args.out) if args.out else ckpt.with_name(ckpt.stem + "_samples.pt")
    save_samples(result, out)
    png = Path(args.png) if args.png else out.with_suffix(".png")
    title = f"{type(module).__name__}, {specs[0].describe().rsplit(' w=', 1)[0]}"
    try:
        plot_samples(result.samples, result.guidance, result.cond, png, nfe=result.nfe, title=title)
    except ValueError as e:  # data that is neither points nor images: the samples file is the result
        print(f"gf sample: no figure ({e}); the samples are in {out}", file=sys.stderr)
        png = None
    summary = {"samples": str(out), "png": None if png is None else str(png), "guidance": result.guidance,
               "nfe": result.nfe, **result.meta}
    print(json.dumps(summary))
    return summary


def _check_unconditional(module, ckpt, guidance) -> None:
    """Without class labels ``gf sample`` samples the null condition: refuse guidance it cannot apply."""
    from gf.nets.base import condition_kind
    from gf.guidance.schedules import guidance_label

    kind = condition_kind(module.net)
    weights = [guidance_label(w) for w in guidance]
    if kind == "none":
        if any(w not in (0.0, 1.0) for w in weights):
            raise ValueError(f"{ckpt}: the net ({type(module.net).__name__}) has no condition, so guidance does "
                             f"nothing and --guidance {','.join(map(str, weights))} would label copies of one "
                             "unconditional sample; pass --guidance 1")
        return
    from gf.tasks import known_tasks

    if any(w != 0.0 for w in weights):
        raise ValueError(
            f"{ckpt}: the net ({type(module.net).__name__} in a {type(module).__name__}) takes a {kind} condition, "
            "which gf sample --ckpt cannot build (it samples class labels, --cond); without one every sample would "
            f"be unconditional whatever --guidance says. Use the task's sampler (gf sample --task NAME --help; tasks: "
            f"{', '.join(known_tasks())}), gf evaluate --task NAME, or module.sample(cond=...) in Python; "
            "--guidance 0 samples the unconditional model on purpose")


def evaluate_main(argv: Sequence[str]):
    from gf.tasks import known_tasks

    task_cls, rest = _task_for("gf evaluate", argv)
    if task_cls is None:
        names = ", ".join(known_tasks()) or "(none installed)"
        sys.exit(f"gf evaluate: --task is required; known tasks: {names}")
    parser = evaluate_parser(task_cls)
    return _run_task("gf evaluate", task_cls, _in_distributed_context(task_cls().run), parser.parse_args(rest))


def evaluate_parser(task_cls) -> argparse.ArgumentParser:
    """The parser of ``gf evaluate --task NAME`` (the options after ``--task NAME``)."""
    parser = OneLineArgumentParser(prog=f"gf evaluate --task {task_cls.name}", description=task_cls.description)
    task_cls.add_arguments(parser)
    return parser


def task_sample_parser(task_cls) -> argparse.ArgumentParser:
    """The parser of ``gf sample --task NAME`` (the options after ``--task NAME``)."""
    parser = OneLineArgumentParser(prog=f"gf sample --task {task_cls.name}",
                                   description=task_cls.sample_description or task_cls.description)
    task_cls.add_sample_arguments(parser)
    return parser


USAGE = """usage: gf {{fit,validate,test,predict,sample,evaluate,select,samplers}} ...

  gf fit -c CONFIG [--key value ...]      train (LightningCLI; also validate, test, predict)
  gf sample --ckpt CKPT [--guidance ...]  samples at several guidance weights -> .pt/.npz + PNG
  gf sample --task NAME [...]             a task's own sampler (tts: --text "..." -> out.wav)
  gf evaluate --task NAME [...]           run a task's evaluation (known: {tasks})
  gf select --val T --test T --metric M   choose settings on validation rows, report them on test
  gf samplers [--markdown]                the registered samplers and their options

  gf fit --help, gf sample --help, gf evaluate --task NAME --help for the options.
  --trust-checkpoint (any command): load checkpoints that need arbitrary pickled objects (can run code)."""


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


def _take_trust_flag(args: list[str]) -> list[str]:
    """``args`` without ``--trust-checkpoint``; when it was there, ``GF_TRUST_CHECKPOINT=1`` (inherited by DDP
    ranks and read by :func:`gf.checkpoint.read_checkpoint`)."""
    if TRUST_FLAG not in args:
        return args
    os.environ[TRUST_ENV] = "1"
    return [a for a in args if a != TRUST_FLAG]


def main(argv: Sequence[str] | None = None) -> None:
    _set_threads()
    trusted_before = os.environ.get(TRUST_ENV)
    args = _take_trust_flag(list(sys.argv[1:] if argv is None else argv))
    if argv is None:
        sys.argv[1:] = args  # LightningCLI (and the DDP launcher's child commands) read sys.argv
    # every subcommand: an input error (a bad option or value, a missing or malformed file or checkpoint
    # (gf.checkpoint.CheckpointError), a config the machine cannot run) is one line on stderr and exit 1
    prog = f"gf {args[0]}" if args and not args[0].startswith("-") else "gf"
    try:
        with reporting_errors(prog):
            _dispatch(args, argv)
    finally:  # a later main() in the same Python process (a notebook, a test) is not trusted by this one's flag
        if trusted_before is None:
            os.environ.pop(TRUST_ENV, None)
        else:
            os.environ[TRUST_ENV] = trusted_before


def samplers_main(argv: Sequence[str]) -> str:
    """``gf samplers``: every registered sampler and option (``--markdown``: the table docs/evaluation.md embeds)."""
    from gf.sampling import all_options, get_sampler, options_markdown, readers, sampler_names

    p = OneLineArgumentParser(prog="gf samplers", description="list the registered samplers and their options")
    p.add_argument("--markdown", action="store_true", help="print the docs' markdown table")
    args = p.parse_args(list(argv))
    if args.markdown:
        text = options_markdown()
    else:
        lines = ["samplers:"]
        for name in sampler_names(aliases=False):
            cls = get_sampler(name)
            nfe = "adaptive" if cls.stages is None else f"{cls.stages} NFE/step"
            alias = f" (= {', '.join(cls.aliases)})" if cls.aliases else ""
            lines.append(f"  {name}{alias} [{nfe}]: {cls.description}")
        lines.append("options:")
        for name, opt in all_options().items():
            lines.append(f"  --{name.replace('_', '-')} (default {opt.default}; {', '.join(readers(name))}): "
                         f"{opt.help}")
        text = "\n".join(lines) + "\n"
    sys.stdout.write(text)
    return text


def _dispatch(args: list[str], argv: Sequence[str] | None) -> None:
    if not args or args[0] in ("-h", "--help"):
        from gf.tasks import known_tasks

        print(USAGE.format(tasks=", ".join(known_tasks()) or "none installed"))
        sys.exit(0 if args else 2)
    if args[0] == "sample":
        sample_main(args[1:])
    elif args and args[0] == "evaluate":
        evaluate_main(args[1:])
    elif args[0] == "select":  # choose on validation rows, report on test (gf.evaluation.selection)
        from gf.evaluation.selection import select_main

        select_main(args[1:])
    elif args[0] == "samplers":
        samplers_main(args[1:])
    else:
        GFCLI(args=None if argv is None else args)


if __name__ == "__main__":
    main()
