"""Training-time monitoring for image models: sample grids (TensorBoard + PNG) with the EMA weights."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from lightning.pytorch import Callback
from lightning.pytorch.callbacks import WeightAveraging
from lightning.pytorch.loggers import TensorBoardLogger

from gf.plotting import plot_samples
from gf.sampling import sample_sweep


def averaged_module(trainer, pl_module):
    """The module holding the EMA weights during fit (Lightning's WeightAveraging copy), else ``pl_module``."""
    for cb in trainer.callbacks:
        if isinstance(cb, WeightAveraging) and getattr(cb, "_average_model", None) is not None:
            return cb._average_model.module
    return pl_module


def image_grid(samples: torch.Tensor, nrow: int) -> torch.Tensor:
    """``(N, C, H, W)`` in [-1, 1] -> one ``(C, rows*H, nrow*W)`` image in [0, 1]."""
    from torchvision.utils import make_grid

    return make_grid(((samples.clamp(-1, 1) + 1) / 2).float(), nrow=nrow, padding=1)


class SampleGridCallback(Callback):
    """Every ``every_n_steps`` optimizer steps and when training ends, sample one image per class at each
    guidance weight with the EMA weights and log the grid (rows = classes, columns = weights) to TensorBoard
    and to ``{default_root_dir}/samples/step_{N}.png`` (``final.png`` at the end).

    Optionally also logs a domain Frechet distance (``fd_classifier``: a classifier checkpoint from
    ``tools/train_classifier.py``) on ``fd_samples`` samples per weight, against the training images.
    """

    def __init__(self, guidance: Sequence[float] = (1.0, 2.0, 3.0), every_n_steps: int = 1000, steps: int = 20,
                 solver: str = "midpoint", num_classes: int = 10, seed: int = 0, fd_classifier: str | None = None,
                 fd_samples: int = 200) -> None:
        super().__init__()
        self.guidance, self.every_n_steps, self.steps, self.solver = list(guidance), every_n_steps, steps, solver
        self.num_classes, self.seed, self.fd_classifier, self.fd_samples = num_classes, seed, fd_classifier, fd_samples

    def _log(self, trainer, pl_module, tag: str) -> None:
        module = averaged_module(trainer, pl_module)
        was_training = module.training
        module.eval()
        cond = torch.arange(self.num_classes)
        res = sample_sweep(module, self.guidance, cond, steps=self.steps, solver=self.solver, seed=self.seed)
        out = Path(trainer.default_root_dir) / "samples"
        if trainer.is_global_zero:
            plot_samples(res.samples, res.guidance, cond, out / f"{tag}.png", nfe=res.nfe,
                         title=f"step {trainer.global_step}, {self.solver} {self.steps} steps (EMA)")
            grid = image_grid(res.samples.transpose(0, 1).reshape(-1, *res.samples.shape[2:]), nrow=len(self.guidance))
            for logger in trainer.loggers:
                if isinstance(logger, TensorBoardLogger):
                    logger.experiment.add_image("samples/guidance_" + "_".join(f"{w:g}" for w in self.guidance),
                                                grid, global_step=trainer.global_step)
        if self.fd_classifier:
            self._log_fd(trainer, pl_module, module)
        module.train(was_training)

    def _log_fd(self, trainer, pl_module, module) -> None:
        from tasks.image.metrics import domain_fd_for_samples

        dm = trainer.datamodule
        cond = torch.arange(self.fd_samples) % self.num_classes
        res = sample_sweep(module, self.guidance, cond, steps=self.steps, solver=self.solver, seed=self.seed + 7)
        for i, w in enumerate(res.guidance):
            fd = domain_fd_for_samples(self.fd_classifier, res.samples[i], dm.train_x[: 2000])
            for logger in trainer.loggers:
                logger.log_metrics({f"fd_domain/w{w:g}": fd}, step=trainer.global_step)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every_n_steps > 0 and step > 0 and step % self.every_n_steps == 0 and step != getattr(self, "_last", -1):
            self._last = step
            self._log(trainer, pl_module, f"step_{step}")

    def on_train_end(self, trainer, pl_module) -> None:
        self._log(trainer, pl_module, "final")
