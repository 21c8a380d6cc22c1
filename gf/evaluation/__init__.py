"""The evaluation layer every task uses: per-call sampling specs, result tables keyed on the weights, provenance,
shared options, periodic evaluation during fit, progress bars and data facts. It imports no task.

* :class:`SampleSpec` (:mod:`gf.sampling.spec`) -- how to sample, passed to ``module.sample(..., spec=...)``;
  :func:`steps_for_nfe`, the one rule from an NFE budget to steps.
* :class:`ResultTable` (:mod:`gf.evaluation.table`) -- rows written atomically after every cell; ``--resume`` keyed
  on a hash of the weights and the spec.
* :func:`provenance` (:mod:`gf.evaluation.provenance`) -- checkpoint, weights hash, step, class, prediction, version.
* :func:`add_eval_arguments`, :func:`add_sampler_arguments`, :func:`sampling_specs`, :func:`default_out`
  (:mod:`gf.evaluation.arguments`).
* :class:`EvaluationTask`, :class:`Cell` (:mod:`gf.evaluation.task`) -- the template of ``gf evaluate --task NAME``:
  a task declares its cells and how to measure one; the template loads, keys, reuses, gathers, writes and prints.
* :class:`PeriodicEval` (:mod:`gf.evaluation.callback`) -- every N steps on rank 0, ``weights: ema|raw``.
* :func:`progress` (:mod:`gf.evaluation.progress`); :mod:`gf.evaluation.data` (``ReferenceImages``, the
  DataModule of a checkpoint).

The seed rule is :mod:`gf.seeds` (training and evaluation share it).
"""

from gf.evaluation.arguments import add_eval_arguments, add_sampler_arguments, default_out, run_dir, sampling_specs
from gf.evaluation.callback import PeriodicEval, averaged_module
from gf.evaluation.data import ReferenceImages, datamodule_from_checkpoint, require_reference_images
from gf.evaluation.progress import progress
from gf.evaluation.provenance import provenance, weights_digest
from gf.sampling.spec import SampleSpec, StepBudget, steps_for_nfe
from gf.evaluation.table import ResultTable
from gf.evaluation.task import Cell, EvaluationTask

__all__ = ["EvaluationTask", "Cell", "SampleSpec", "StepBudget", "steps_for_nfe", "ResultTable", "provenance", "weights_digest",
           "add_eval_arguments", "add_sampler_arguments", "sampling_specs", "default_out", "run_dir", "PeriodicEval",
           "averaged_module", "progress", "ReferenceImages", "datamodule_from_checkpoint", "require_reference_images"]
