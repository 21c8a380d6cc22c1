"""Lightning callbacks of the core."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import torch
from lightning.pytorch.callbacks import BasePredictionWriter


class SamplesWriter(BasePredictionWriter):
    """Writes the samples of ``gf predict`` to ``{output_dir}/predictions_rank{R}.pt``.

    The file holds ``samples`` and ``cond`` (all predict batches concatenated, in the order of
    ``batch_indices``) with the NFE of every batch and the sampler settings (``guidance``, ``steps``, ``solver`` and
    ``sampling``, the fields of the module's :meth:`~gf.module.GuidedFlowModule.default_spec`); ``output_dir``
    defaults to the trainer's ``default_root_dir``.
    """

    def __init__(self, output_dir: str | None = None) -> None:
        super().__init__(write_interval="epoch")
        self.output_dir = output_dir

    def write_on_epoch_end(self, trainer, pl_module, predictions: Sequence[Any], batch_indices: Sequence[Any]) -> None:
        out = Path(self.output_dir or trainer.default_root_dir)
        out.mkdir(parents=True, exist_ok=True)
        samples = torch.cat([p["samples"].cpu() for p in predictions]) if predictions else torch.empty(0)
        conds = [p["cond"] for p in predictions if p.get("cond") is not None]
        cond = torch.cat([c.cpu() for c in conds]) if conds and all(isinstance(c, torch.Tensor) for c in conds) else conds
        path = out / f"predictions_rank{trainer.global_rank}.pt"
        spec = pl_module.default_spec()  # what predict_step sampled with: the module's ``sampling``
        torch.save({"samples": samples, "cond": cond, "batch_indices": batch_indices,
                    "nfe": [p["nfe"] for p in predictions], "guidance": spec.label,
                    "steps": spec.steps, "solver": spec.solver, "sampling": spec.fields()}, path)
