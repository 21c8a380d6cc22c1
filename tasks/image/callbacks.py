"""Training-time monitoring for image models (:class:`gf.evaluation.PeriodicEval`): sample grids (TensorBoard + PNG)
and FID on a few samples, with the EMA weights by default."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import torch
from lightning.pytorch.loggers import TensorBoardLogger

from gf.evaluation import PeriodicEval, SampleSpec, require_reference_images
from gf.plotting import plot_samples
from gf.evaluation.sweep import sample_sweep, sweep_batches

__all__ = ["SampleGridCallback", "FIDCallback", "image_grid"]


def image_grid(samples: torch.Tensor, nrow: int) -> torch.Tensor:
    """``(N, C, H, W)`` in [-1, 1] -> one ``(C, rows*H, nrow*W)`` image in [0, 1]."""
    from torchvision.utils import make_grid

    return make_grid(((samples.clamp(-1, 1) + 1) / 2).float(), nrow=nrow, padding=1)


#: the spec fields an image callback sets with its own arguments (the guidance sweep, the samples' seed)
_OWN = {"guidance": "guidance", "seed": "seed"}


def _how(spec: SampleSpec) -> str:
    """``midpoint 10 steps`` / ``dopri5``: the sampler of a grid's title."""
    return spec.solver + (f" {spec.steps} steps" if spec.steps is not None else "")


class SampleGridCallback(PeriodicEval):
    """Every ``every_n_steps`` optimizer steps and when training ends, sample ``per_class`` images per class at each
    guidance weight (the same noise for every weight) and log the grid (rows = classes, a block of ``per_class``
    columns per weight) to TensorBoard and to ``{default_root_dir}/samples/step_{N}.png`` (``final.png`` at the end).

    ``sampling``: the grid's sampler as fields of a :class:`gf.sampling.SampleSpec` (``solver``, ``steps``,
    ``precision``, ...) over the module's own ``sampling`` spec (``{}``/``None``: the module's); ``guidance`` (the
    weights swept) and ``seed`` are this callback's own arguments. ``weights`` (``ema``, the default, or ``raw``:
    :class:`gf.evaluation.PeriodicEval`). FID during training is :class:`FIDCallback`.
    """

    def __init__(self, guidance: Sequence[float | str] = (1.0, 2.0, 3.0), every_n_steps: int = 1000,
                 sampling: dict[str, Any] | None = None, num_classes: int = 10, seed: int = 0, per_class: int = 8,
                 weights: str = "ema", guide: str | None = None) -> None:
        super().__init__(every_n_steps=every_n_steps, weights=weights, at_end=True, guide=guide)
        if per_class < 1:
            raise ValueError(f"SampleGridCallback: per_class must be >= 1, got {per_class}")
        self.per_class = int(per_class)
        self.guidance, self.sampling = list(guidance), self.check_sampling(sampling, own=_OWN)
        self.num_classes, self.seed = num_classes, seed
        self._grid = None

    def evaluate(self, trainer, pl_module, module, step: int, tag: str) -> None:
        cond = torch.arange(self.num_classes).repeat_interleave(self.per_class)
        reused = self._grid is not None and self._grid[0] == step  # final == the last periodic grid
        if reused:
            spec, res = self._grid[1]
        else:
            spec = self.sample_spec(module, seed=self.seed)
            res = sample_sweep(module, self.guidance, cond, spec=spec)
            self._grid = (step, (spec, res))
        out = Path(trainer.default_root_dir) / "samples"
        precision = res.meta["precision"]
        plot_samples(res.samples, res.guidance, cond, out / f"{tag}.png", nfe=res.nfe,
                     title=f"step {step}, {_how(spec)} ({self.weights.upper()}"
                           f"{', ' + precision if precision != '32' else ''})", per_class=self.per_class)
        if reused:
            return
        # rows = classes; each row holds the per_class samples of every weight, weight-major
        w = res.samples.shape[0]
        per_row = res.samples.reshape(w, self.num_classes, self.per_class, *res.samples.shape[2:]).transpose(0, 1)
        grid = image_grid(per_row.reshape(-1, *res.samples.shape[2:]), nrow=w * self.per_class)
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                logger.experiment.add_image("samples/guidance_" + "_".join(str(g) for g in res.guidance), grid,
                                            global_step=step)


class FIDCallback(PeriodicEval):
    """Every ``every_n_steps`` optimizer steps, Inception FID of ``num_samples`` samples per guidance weight against
    the training data's reference statistics, logged as ``val/fid`` (the first weight) and ``val/fid_w{w}``.

    ``classifier`` (a real-data classifier of ``tools/train_classifier.py``) measures the domain Frechet distance in
    its penultimate features instead (fast; logged as ``val/fd`` and ``val/fd_w{w}``).

    The reference statistics (``ref_num`` images of ``ref_split``, all when ``None``) come from the DataModule's
    ``reference_images`` (:class:`gf.evaluation.data.ReferenceImages`), computed once and cached in ``ref_cache``
    (default ``{default_root_dir}/fid_refs``); ``ref_stats`` takes a published statistics file instead
    (:func:`tasks.image.metrics.read_stats_file`). Runs on rank 0 (other ranks wait at their next collective): keep
    ``num_samples`` small during training; the paper's 50,000-sample FID is ``gf evaluate --task image``.

    ``sampling``: the sampler as fields of a :class:`gf.sampling.SampleSpec` (``solver``, ``steps``, ``precision``,
    ...) over the module's own ``sampling`` spec (``{}``/``None``: the module's); ``guidance`` (the weights swept)
    and ``seed`` are this callback's own arguments.
    """

    def __init__(self, every_n_steps: int = 10000, num_samples: int = 1000, guidance: Sequence[float | str] = (1.0,),
                 sampling: dict[str, Any] | None = None, seed: int = 0, batch_size: int = 250,
                 ref_split: str = "train", ref_num: int | None = 10000, ref_stats: str | None = None,
                 ref_cache: str | None = None, inception: str | None = None, classifier: str | None = None,
                 weights: str = "ema", at_end: bool = False, guide: str | None = None) -> None:
        super().__init__(every_n_steps=every_n_steps, weights=weights, at_end=at_end, guide=guide)
        if num_samples < 2:
            raise ValueError(f"FIDCallback: num_samples must be >= 2, got {num_samples}")
        self.num_samples, self.guidance = int(num_samples), list(guidance)
        self.sampling = self.check_sampling(sampling, own=_OWN)
        self.seed, self.batch_size = seed, int(batch_size)
        self.ref_split, self.ref_num, self.ref_stats, self.ref_cache = ref_split, ref_num, ref_stats, ref_cache
        self.inception, self.classifier = inception, classifier
        self.metric = "fd" if classifier else "fid"
        self._extractor = self._ref = None
        self.history: list[tuple[int, dict]] = []

    def _setup(self, trainer, device) -> None:
        from tasks.image.metrics import ClassifierFeatures, InceptionFeatures, read_stats_file, reference_stats

        self._extractor = (ClassifierFeatures(self.classifier) if self.classifier else
                           InceptionFeatures(self.inception)).to(device)
        if self.ref_stats:
            self._ref = read_stats_file(self.ref_stats, self._extractor, progress=False)
            return
        dm = require_reference_images(trainer.datamodule, "FIDCallback")
        cache = Path(self.ref_cache) if self.ref_cache else Path(trainer.default_root_dir) / "fid_refs"
        self._ref = reference_stats(self._extractor, dm, self.ref_split, self.ref_num, cache, progress=False,
                                    device=device)

    def evaluate(self, trainer, pl_module, module, step: int, tag: str) -> None:
        from tasks.image.metrics import FeatureMoments, frechet_distance

        device = next(module.parameters()).device
        if self._extractor is None:
            self._setup(trainer, device)
        num_classes = int(trainer.datamodule.num_classes)
        labels = torch.arange(self.num_samples) % num_classes
        base = self.sample_spec(module, seed=self.seed)
        specs = [base.replace(guidance=w) for w in self.guidance]
        moments = [FeatureMoments(self._extractor.num_features) for _ in specs]
        for _, _, sols in sweep_batches(module, specs, labels, batch_size=self.batch_size):
            for m, sol in zip(moments, sols):
                m.add(self._extractor, sol.x)
        values, name = {}, self.metric
        for spec, m in zip(specs, moments):
            values[f"val/{name}_w{spec.label}"] = frechet_distance(self._extractor, self._ref, m)
        values[f"val/{name}"] = values[f"val/{name}_w{specs[0].label}"]
        self.history.append((step, values))
        self.log_metrics(trainer, pl_module, values, step)
