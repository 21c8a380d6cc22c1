"""The template of ``gf evaluate --task NAME``: a task says what it measures, :class:`EvaluationTask` does the rest.

A task declares its name, defaults (``guidance_default``, ``batch_size_default``, the printed ``columns``, ...),
its own options (:meth:`~EvaluationTask.add_task_arguments`), the **cells** to measure (:meth:`~EvaluationTask.cells`:
each a :class:`Cell`, sampling specs and the task's own fields) and how to **measure** one
(:meth:`~EvaluationTask.measure`: the values of its rows). The template, the same for every task:

1. resolves ``--ckpt`` (a file, or a run / checkpoints folder: its newest ``last*.ckpt``; with
   ``several_checkpoints`` a comma-separated list, each ``PATH`` or ``PATH@solver+solver``), refuses sampler options
   no chosen solver reads, loads each checkpoint on this rank's device (:meth:`~EvaluationTask.load`) and takes its
   :func:`~gf.evaluation.provenance`;
2. keys each row of a cell on the weights, its spec, the cell's fields and what the sampler's noise depends on
   (:meth:`~EvaluationTask.noise_key`: the batch size and the device, through :func:`gf.sampling.noise_fields`), so no
   task writes those by hand;
3. with ``--resume`` reuses the rows an earlier table holds for those keys (:meth:`~EvaluationTask.reusable` may
   refuse one) and measures only the others;
4. writes every row, as it comes, to its :class:`~gf.evaluation.ResultTable` (``--out``, default ``RUN/eval/TASK``;
   a cell's ``table`` names another one, ``{out}_{table}``): the spec's fields, the cell's, the measured values,
   the provenance and the ``device``;
5. prints each computed row (``row_columns``) and, at the end, each table (``columns``) on rank 0, then calls
   :meth:`~EvaluationTask.finish` (figures) per table.

Under ``torchrun`` every rank runs the same cells in the same order; :meth:`~EvaluationTask.measure` splits its work
with :meth:`~EvaluationTask.split` and returns the rows on rank 0 after :meth:`~EvaluationTask.gather` (``None`` on
the other ranks, which write and print nothing). :meth:`~EvaluationTask.sweep` samples a cell's specs from the same
noise, split across the ranks (:func:`gf.evaluation.sweep.sample_sweep`); :meth:`~EvaluationTask.progress` is a
progress bar that ``--no-progress`` turns off. The template imports no task.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import os
from abc import abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import torch

from gf.distributed import current, gather_ordered, gather_to_rank0, split_indices
from gf.evaluation.arguments import (add_eval_arguments, add_sampler_arguments, check_sampler_options, default_out,
                                     sampling_specs)
from gf.evaluation.progress import progress as progress_bar
from gf.evaluation.provenance import provenance
from gf.evaluation.sweep import load_module, resolve_checkpoint, sample_sweep
from gf.evaluation.table import ResultTable, format_table
from gf.sampling.spec import noise_fields
from gf.tasks import Task

__all__ = ["Cell", "EvaluationTask", "file_sha256"]


@dataclass
class Cell:
    """One measurement: ``specs`` (one row each; a sweep's specs differ only in the guidance and share their
    starting noise) and the task's own settings. Each spec's row must not depend on the other specs of the cell
    (they share work, not results): ``--resume`` measures a cell with only the specs whose rows are missing.

    ``fields`` are keyed and written in every row; ``hidden`` are keyed only (long lists, e.g. utterance ids);
    ``info`` are written only (descriptions, the paths of files keyed by their content). ``table`` picks the
    output (``None``: the task's ``--out``; a name: ``{out}_{name}``), ``label`` the progress bar's text, and
    ``data`` is anything :meth:`EvaluationTask.measure` needs (neither keyed nor written).
    """

    specs: Sequence[Any]
    fields: dict[str, Any] = field(default_factory=dict)
    hidden: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    table: str | None = None
    label: str = ""
    data: Any = None


@functools.lru_cache(maxsize=256)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex), cached per path, size and modification time: a file's identity in a key,
    where its path would miss an edit and its move would look new."""
    p = os.path.realpath(path)
    st = os.stat(p)
    return _sha256(p, st.st_size, st.st_mtime_ns)


class EvaluationTask(Task):
    """The template of an evaluation task (module docstring). Subclasses implement :meth:`cells` and
    :meth:`measure`, and may set the class attributes below and override the hooks."""

    #: ``--guidance`` default (a list of weights or schedules; ``None``: the task chooses, see :meth:`guidance`)
    guidance_default: Sequence | None = None
    #: appended to ``--guidance``'s help (e.g. "; default 1,2,3")
    guidance_help: str = ""
    #: which of ``--steps`` and ``--nfe`` the task takes
    budgets: str = "steps,nfe"
    #: whether ``--ckpt`` takes several checkpoints (``a,b@midpoint+ddim``) into one table
    several_checkpoints: bool = False
    #: ``--batch-size`` default (``None``: the task has no such option); see :meth:`batch_size`
    batch_size_default: int | None = None
    batch_size_help: str = "samples per sampling batch"
    #: where the starting noise comes from, which says what every key holds besides a stochastic sampler's
    #: batch size and noise device: ``"root"``, the root stream of the spec's seed (the same for any batch size
    #: and device, :func:`gf.evaluation.sweep.sample_sweep`); ``"batch"``, drawn per batch on the CPU (the batch
    #: size counts); ``"device"``, drawn per batch on the model's device (the batch size and device count)
    starting_noise: str = "root"
    #: the columns printed at the end, per table (those no row has are left out)
    columns: Sequence[str] | None = None
    #: the columns printed as each row is computed (``None``: none)
    row_columns: Sequence[str] | None = None

    # --- options -------------------------------------------------------------------------------------------------
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        add_eval_arguments(parser, several_checkpoints=cls.several_checkpoints)
        add_sampler_arguments(parser, guidance_default=cls.guidance_default, guidance_help=cls.guidance_help,
                              budgets=cls.budgets)
        if cls.batch_size_default is not None:
            parser.add_argument("--batch-size", type=int, default=cls.batch_size_default,
                                help=f"{cls.batch_size_help} (default {cls.batch_size_default})")
        cls.add_task_arguments(parser)

    @classmethod
    def add_task_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the task's own options."""

    # --- what a task declares ------------------------------------------------------------------------------------
    @abstractmethod
    def cells(self) -> Iterable[Cell]:
        """The cells of the checkpoint now loaded (:attr:`module`, :attr:`ckpt`), in order."""

    @abstractmethod
    def measure(self, cell: Cell) -> list[dict] | None:
        """The measured values of ``cell``'s rows, one dict per spec, on rank 0; ``None`` on the other ranks."""

    # --- hooks ---------------------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Check the task's options, before any checkpoint is read (:attr:`args` is set)."""

    def load(self, ckpt: Path):
        """The module of ``ckpt`` on :attr:`device`."""
        return load_module(ckpt, device=self.device)

    def reusable(self, row: dict) -> bool:
        """Whether an earlier row of the same key serves this run (judged on rank 0)."""
        return True

    def out_path(self, table: str | None = None) -> Path:
        """The prefix of a table: ``--out`` (default ``RUN/eval/NAME`` of the first checkpoint), and
        ``{out}_{table}`` for a named one."""
        base = default_out(self.checkpoints[0][0], self.name, self.args.out)
        return base if table is None else base.with_name(f"{base.name}_{table}")

    def finish(self, table: ResultTable, name: str | None) -> None:
        """After the table ``name`` is printed, on rank 0 (figures, a closing line)."""

    # --- the run -------------------------------------------------------------------------------------------------
    def run(self, args: argparse.Namespace) -> list[dict]:
        self.args = args
        self.ctx = current()
        self.device = self.ctx.resolve_device(args.device)
        self.tables: dict[str | None, ResultTable] = {}
        self.setup()
        self.checkpoints = self._checkpoints()
        for ckpt, own in self.checkpoints:
            self.ckpt, self._own_solvers = ckpt, own
            self.module = self.load(ckpt)
            self.prov = provenance(self.module, ckpt)
            self._specs = None
            for cell in self.cells():
                self._run_cell(cell)
        rows = []
        for name, table in self.tables.items():
            rows += table.rows
            if self.ctx.is_main and table.rows:
                if self.columns:
                    present = [c for c in self.columns if any(c in r for r in table.rows)]
                    print(format_table(table.rows, present), flush=True)
                self.finish(table, name)
        return rows

    def _checkpoints(self) -> list[tuple[Path, list[str] | None]]:
        args = self.args
        if self.several_checkpoints:
            items = []
            for item in [c.strip() for c in args.ckpt.split(",") if c.strip()]:
                path, _, own = item.partition("@")
                items.append((resolve_checkpoint(path), [s for s in own.split("+") if s] or None))
            if not items:
                raise ValueError(f"--ckpt {args.ckpt!r} names no checkpoint")
        else:
            items = [(resolve_checkpoint(args.ckpt), None)]
        # the sampler options against every solver of every checkpoint, once, when the solvers are known before
        # loading (else per checkpoint, against its default solver)
        every = sorted({s for _, own in items for s in (own or getattr(args, "solver", None) or [])})
        self._checked = bool(every) and all(own or getattr(args, "solver", None) for _, own in items)
        if self._checked:
            check_sampler_options(args, every)
        return items

    def _table(self, name: str | None) -> ResultTable:
        if name not in self.tables:
            self.tables[name] = ResultTable(self.out_path(name), resume=getattr(self.args, "resume", False),
                                            ctx=self.ctx,
                                            reuse_other_code=getattr(self.args, "reuse_other_code", False))
        return self.tables[name]

    def keys(self, cell: Cell, table: ResultTable | None = None) -> list[str]:
        """The keys of ``cell``'s rows: the provenance, each spec, the task's name, the cell's fields and hidden
        fields, and :meth:`noise_key`."""
        table = table if table is not None else self._table(cell.table)
        return [table.key(self.prov, spec, task=self.name, **cell.fields, **cell.hidden, **self.noise_key(spec))
                for spec in cell.specs]

    def _run_cell(self, cell: Cell) -> None:
        table = self._table(cell.table)
        keys = self.keys(cell, table)
        earlier = [table.lookup_all([k], accept=self.reusable) for k in keys]  # the same on every rank
        for rows in earlier:
            if rows is not None:
                table.add_reused(rows)
        todo = [i for i, rows in enumerate(earlier) if rows is None]
        if not todo:
            return
        if len(todo) < len(keys):  # measure only the specs whose rows are missing (each spec's rows are its own)
            cell = dataclasses.replace(cell, specs=[cell.specs[i] for i in todo])
            keys = [keys[i] for i in todo]
        measured = self.measure(cell)
        if measured is None:  # not rank 0: its share went to rank 0
            return
        if len(measured) != len(cell.specs):
            raise RuntimeError(f"{type(self).__name__}.measure returned {len(measured)} rows for "
                               f"{len(cell.specs)} specs")
        for spec, key, values in zip(cell.specs, keys, measured):
            row = {**spec.fields(), "task": self.name, **cell.fields, **cell.info, **self.noise_key(spec), **values,
                   **self.prov, "device": str(self.model_device)}
            stored = table.add(row, key=key)
            if self.row_columns and self.ctx.is_main:
                print(format_table([stored], [c for c in self.row_columns if c in stored]), flush=True)

    # --- helpers for cells() and measure() -----------------------------------------------------------------------
    @property
    def model_device(self) -> torch.device:
        """The device the loaded module's weights are on."""
        return next(self.module.parameters()).device

    def batch_size(self) -> int:
        """Samples drawn together (``--batch-size`` where the task has it, else :meth:`sweep`'s 1024): a stochastic
        sampler draws its injected noise per batch, so rows of another batch size are other cells."""
        return getattr(self.args, "batch_size", None) or self.batch_size_default or 1024

    def noise_key(self, spec) -> dict[str, Any]:
        """What the noise of ``spec``'s samples depends on besides the seed: for a stochastic sampler the batch
        size and the noise device (:func:`gf.sampling.noise_fields`); always, when ``starting_noise`` is drawn per
        batch."""
        out = noise_fields([spec], self.batch_size(), self.model_device)
        if self.starting_noise in ("batch", "device"):
            out.setdefault("batch_size", self.batch_size())
        if self.starting_noise == "device":
            out.setdefault("noise_device", self.model_device.type)
        return out

    def specs(self) -> list:
        """The sampling specs of the sampler options for the loaded checkpoint (guidance left at its default;
        :func:`gf.evaluation.sampling_specs`); a checkpoint given as ``PATH@a+b`` samples with solvers a and b."""
        if self._specs is None:
            args = self.args
            if self._own_solvers:
                args = argparse.Namespace(**{**vars(args), "solver": self._own_solvers})
            self._specs = sampling_specs(args, self.module, announce=self.ctx.is_main, check=not self._checked)
        return self._specs

    def guidance(self) -> list:
        """The guidance weights (and schedules) to sweep: ``--guidance``."""
        return list(self.args.guidance) if self.args.guidance is not None else []

    def sweeps(self, guidance: Sequence | None = None) -> list[list]:
        """Each of :meth:`specs` under every guidance weight (default :meth:`guidance`): one list per spec."""
        ws = self.guidance() if guidance is None else list(guidance)
        return [[base.replace(guidance=w) for w in ws] for base in self.specs()]

    def sweep(self, cell: Cell, cond: torch.Tensor | None = None, num_samples: int | None = None):
        """Samples of every spec of ``cell`` from the same starting noise, split across the ranks: a
        :class:`gf.evaluation.sweep.SweepResult` on rank 0, ``None`` elsewhere."""
        return sample_sweep(self.module, [s.guidance for s in cell.specs], cond, num_samples=num_samples,
                            spec=cell.specs[0], batch_size=self.batch_size(), dist=self.ctx,
                            progress=self.bar_label(cell.label or cell.specs[0].describe()))

    def split(self, n: int) -> list[int]:
        """The indices of ``n`` work items this rank computes (round-robin)."""
        return split_indices(n, self.ctx)

    def gather(self, local: list, n: int) -> list | None:
        """This rank's results of its :meth:`split` items, gathered on rank 0 in item order (``None`` elsewhere)."""
        return gather_ordered(local, n, self.ctx)

    def gather_to_main(self, obj: Any) -> list | None:
        """Every rank's ``obj`` on rank 0, indexed by rank (``None`` elsewhere)."""
        return gather_to_rank0(obj, self.ctx)

    def bar_label(self, text: str) -> str | bool:
        """A progress bar's label, or ``False`` with ``--no-progress``."""
        return False if getattr(self.args, "no_progress", False) else text

    def progress(self, iterable: Iterable, desc: str, unit: str = "it"):
        """A progress bar over ``iterable`` (rank 0; off with ``--no-progress``)."""
        return progress_bar(iterable, desc=desc, unit=unit, enabled=not getattr(self.args, "no_progress", False))

    def say(self, *message: Any) -> None:
        """Print on rank 0."""
        if self.ctx.is_main:
            print(*message, flush=True)
