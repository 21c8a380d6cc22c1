"""Training-time monitoring for image models: sample grids (TensorBoard + PNG) with the EMA weights."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from lightning.pytorch import Callback
from lightning.pytorch.callbacks import WeightAveraging
from lightning.pytorch.loggers import TensorBoardLogger

from gf.plotting import plot_samples
from gf.precision import check_precision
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
    """Every ``every_n_steps`` optimizer steps and when training ends, sample ``per_class`` images per class at
    each guidance weight with the EMA weights (the same noise for every weight) and log the grid (rows =
    classes, a block of ``per_class`` columns per weight) to TensorBoard and to
    ``{default_root_dir}/samples/step_{N}.png`` (``final.png`` at the end).

    Optionally also logs Frechet distances on ``fd_samples`` samples per weight against ``fd_ref_num``
    training images (in-memory DataModules): the domain FD in a real-data classifier's features
    (``fd_classifier``, from ``tools/train_classifier.py``) and/or Inception FID (``fid: true``; about 3 minutes
    per 1,000 images on 2 CPU cores). Reference statistics are cached in ``{default_root_dir}/fid_refs``.
    ``precision`` (``"32"``, ``"bf16"``; default: the module's ``sample_precision``) is the grid's sampling
    precision (:mod:`gf.precision`).
    """

    def __init__(self, guidance: Sequence[float | str] = (1.0, 2.0, 3.0), every_n_steps: int = 1000, steps: int = 20,
                 solver: str = "midpoint", num_classes: int = 10, seed: int = 0, fd_classifier: str | None = None,
                 fid: bool = False, fd_samples: int = 200, fd_ref_num: int = 1000, per_class: int = 8,
                 precision: str | None = None) -> None:
        super().__init__()
        if per_class < 1:
            raise ValueError(f"SampleGridCallback: per_class must be >= 1, got {per_class}")
        self.per_class = int(per_class)
        self.guidance, self.every_n_steps, self.steps, self.solver = list(guidance), every_n_steps, steps, solver
        self.num_classes, self.seed, self.fd_classifier, self.fid = num_classes, seed, fd_classifier, fid
        self.fd_samples, self.fd_ref_num = fd_samples, fd_ref_num
        self.precision = check_precision(precision, "SampleGridCallback precision") if precision is not None else None
        self._extractors = None

    def _log(self, trainer, pl_module, tag: str) -> None:
        module = averaged_module(trainer, pl_module)
        was_training = module.training
        module.eval()
        cond = torch.arange(self.num_classes).repeat_interleave(self.per_class)
        reused = getattr(self, "_grid", (None, None))[0] == trainer.global_step  # final == the last periodic grid
        if reused:
            res = self._grid[1]
        else:
            res = sample_sweep(module, self.guidance, cond, steps=self.steps, solver=self.solver, seed=self.seed,
                               precision=self.precision)
            self._grid = (trainer.global_step, res)
        out = Path(trainer.default_root_dir) / "samples"
        if trainer.is_global_zero:
            plot_samples(res.samples, res.guidance, cond, out / f"{tag}.png", nfe=res.nfe,
                         title=f"step {trainer.global_step}, {self.solver} {self.steps} steps (EMA"
                               f"{', ' + res.meta['precision'] if res.meta['precision'] != '32' else ''})",
                         per_class=self.per_class)
            # rows = classes; each row holds the per_class samples of every weight, weight-major
            w, n = res.samples.shape[:2]
            per_row = res.samples.reshape(w, self.num_classes, self.per_class, *res.samples.shape[2:]).transpose(0, 1)
            grid = image_grid(per_row.reshape(-1, *res.samples.shape[2:]), nrow=w * self.per_class)
            for logger in trainer.loggers if not reused else []:
                if isinstance(logger, TensorBoardLogger):
                    logger.experiment.add_image("samples/guidance_" + "_".join(str(w) for w in res.guidance),
                                                grid, global_step=trainer.global_step)
        if (self.fd_classifier or self.fid) and not reused:
            self._log_fd(trainer, module)
        module.train(was_training)

    def _log_fd(self, trainer, module) -> None:
        from tasks.image.metrics import ClassifierFeatures, InceptionFeatures, frechet_distance, reference_stats

        dm = trainer.datamodule
        if self._extractors is None:
            self._extractors = {}
            if self.fd_classifier:
                self._extractors["fd_domain"] = ClassifierFeatures(self.fd_classifier)
            if self.fid:
                self._extractors["fid"] = InceptionFeatures()
            real = dm.train_x[: self.fd_ref_num]
            name = getattr(dm, "dataset_name", type(dm).__name__) + "-train"
            cache = Path(trainer.default_root_dir) / "fid_refs"
            self._refs = {k: reference_stats(e, real, name, cache)[:3] for k, e in self._extractors.items()}
        cond = torch.arange(self.fd_samples) % self.num_classes
        res = sample_sweep(module, self.guidance, cond, steps=self.steps, solver=self.solver, seed=self.seed + 7,
                           precision=self.precision)
        for key, ext in self._extractors.items():
            for i, w in enumerate(res.guidance):
                value = frechet_distance(ext, self._refs[key], res.samples[i])
                for logger in trainer.loggers:
                    logger.log_metrics({f"{key}/w{w}_nfe{res.nfe[i]:g}": value}, step=trainer.global_step)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every_n_steps > 0 and step > 0 and step % self.every_n_steps == 0 and step != getattr(self, "_last", -1):
            self._last = step
            self._log(trainer, pl_module, f"step_{step}")

    def on_train_end(self, trainer, pl_module) -> None:
        self._log(trainer, pl_module, "final")
