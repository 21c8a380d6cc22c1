"""``TTSFlowModule``: a Voicebox-style infilling flow on mel spectrograms with a jointly trained duration model.

Training (Voicebox, Le et al. 2023, with the paper's per-sample guidance dropout, ``algo:training``). For a batch of
normalized log-mels ``x1`` (B, T, M) with frame-aligned phones::

    m ~ a contiguous span of 70-100% of each sample's valid frames (all of them with probability p_text_only)
    context = x1 * (1 - m)                                   (the audio the model may see)
    b ~ Bernoulli(p_uncond) per sample: phones and context both replaced by the null condition
    b_text ~ Bernoulli(p_drop_text), b_prompt ~ Bernoulli(p_drop_prompt) per sample, independently (default 0):
        the text alone (cond["drop_text"]) or the context alone (cond["drop_prompt"]) dropped, on top of b
    loss = CFM loss of e:cfm_loss on the frames in m only    (GuidedFlowModule.loss with loss_mask=m)
         + duration_weight * L1(log(1 + d_hat), log(1 + d)) on a masked span of phones (DurationPredictor)
         + prior_weight * mean_{valid frames} ||mu - x1||^2 / M   (only with a net built with prior: true)

**Prior** (Grad-TTS, Matcha-TTS; the net's ``prior: true``): ``mu = net.prior_mel(cond)`` (B, T, M) is the
text's predicted mel mean, regressed on the mel over all valid frames and given to the flow net as an input.
With ``prior_source: true`` the flow moves the residual ``z = x1 - sg(mu)`` instead of ``x1``: its path is
``z_t = alpha_t z + sigma_t eps``, i.e. ``x_t = mu + z_t``; on FM-OT ``x_t = mu + t (x1 - mu) + (1 - t) eps``, a
flow from the source ``N(mu, I)`` to the data. ``mu`` does not depend on ``t``, so ``dx_t = dz_t`` and the
velocity is unchanged: the net regresses the same target, and every sampler (ODE solvers, the ancestral/path
samplers, MeanFlow's jumps) runs unchanged on ``z`` from ``N(0, I)``; :meth:`TTSFlowModule.synthesize` adds
``mu`` back (``sample`` alone returns ``z``). The context in the condition stays the real mel. The null half of
the guided field sees no text and ``mu = 0``, so guidance acts on the residual's distribution.

Sampling: the guided field ``(1 - w) u(x | null) + w u(x | phones, context)`` (``w = 1``: unguided) from
``x0 ~ N(0, I)`` at ``t = 0`` to ``t = 1``, one batched forward per evaluation. Continuation: the context is the
prompt's mel and zeros after it; the phones are the prompt's aligned phones followed by the text's phones with
predicted durations. Text-only: no context at all (a fully masked context, as with ``p_text_only``). A net that
:attr:`~gf.nets.voicebox.VoiceboxNet.needs_phone_sequence` (a text encoder, phone position or prior) also gets the
phone sequence ``phone_ids``, its ``durations`` and ``phone_mask`` (B, P) in the condition.

The data module's :meth:`datamodules.mel.MelDataModule.metadata` (mel front-end, phone vocabulary, normalization
statistics, speakers) is its state, which Lightning saves in every checkpoint and the module reads back as
``tts_meta`` (:mod:`gf.evaluation.data`; checkpoints of earlier versions kept a copy in ``checkpoint["gf_tts"]``,
still read), so a checkpoint alone synthesises and is evaluated with the front-end it was trained on.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch import Tensor, nn

from datamodules.audio import MelFrontend
from datamodules.mel import PhoneVocab
from gf.module import GuidedFlowModule
from gf.paths import Scheduler
from gf.guidance.schedules import GuidanceSchedule, weight_at
from gf.training.objective import TrainingObjective
from tasks.tts.duration import DurationPredictor

__all__ = ["Prompt", "SynthesisOutput", "TTSFlowModule", "draw_frame_spans"]


def draw_frame_spans(lengths: Tensor, max_len: int, fraction: Sequence[float] = (0.7, 1.0), p_all: float = 0.0,
                     generator: torch.Generator | None = None) -> Tensor:
    """A bool ``(B, max_len)`` mask: per sample a contiguous span of ``U(fraction)`` of its ``lengths[b]`` frames.

    With probability ``p_all`` a sample's span is all its frames. Frames at or past ``lengths[b]`` are never masked.
    """
    b = lengths.shape[0]
    dev = lengths.device
    lo, hi = float(fraction[0]), float(fraction[1])
    u = torch.rand(b, generator=generator, device=dev)
    frac = lo + (hi - lo) * u
    span = torch.ceil(frac * lengths.float()).long().clamp(min=1)
    span = torch.minimum(span, lengths)
    if p_all > 0:
        everything = torch.rand(b, generator=generator, device=dev) < p_all
        span = torch.where(everything, lengths, span)
    start = (torch.rand(b, generator=generator, device=dev) * (lengths - span + 1).float()).floor().long()
    idx = torch.arange(max_len, device=dev)[None, :]
    return (idx >= start[:, None]) & (idx < (start + span)[:, None])


@dataclass
class Prompt:
    """An audio prompt: its normalized mel ``(Tp, M)``, the phone ids spoken in it and their frame durations."""

    mel: Tensor
    phone_ids: list[int]
    durations: list[int]

    def __post_init__(self) -> None:
        if len(self.phone_ids) != len(self.durations):
            raise ValueError(f"prompt has {len(self.phone_ids)} phones but {len(self.durations)} durations")
        if sum(self.durations) != self.mel.shape[0]:
            raise ValueError(f"prompt durations sum to {sum(self.durations)} frames but its mel has {self.mel.shape[0]}")


@dataclass
class SynthesisOutput:
    """Generated mels (normalized, ``(T_b, M)`` each, the prompt frames included) and where the prompt ends."""

    mels: list[Tensor]
    prompt_frames: list[int]
    durations: list[list[int]]
    nfe: int
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)


class TTSFlowModule(GuidedFlowModule):
    """Zero-shot TTS as a guided flow: :class:`gf.nets.voicebox.VoiceboxNet` plus a :class:`DurationPredictor`.

    Args:
        net: the mel net (``VoiceboxNet``), called with ``cond = {"phones", "context", "frame_mask"}``, plus
            ``"phone_ids"``, ``"durations"`` and ``"phone_mask"`` when it ``needs_phone_sequence``.
        p_uncond: per-sample probability of dropping phones and context together (Voicebox: 0.2).
        p_drop_text, p_drop_prompt: per-sample probabilities, independent of each other and of ``p_uncond``, of
            dropping the text alone / the context alone (``cond["drop_text"]`` / ``cond["drop_prompt"]``), so that
            each part can be guided separately; 0 (default): no such draw.
        prior_weight: the weight of the prior's loss ``mean ||mu - x1||^2`` over the valid frames (a net built with
            ``prior: true``; logged as ``train/prior_loss``, ``val/prior_loss``).
        prior_source: flow on the residual ``x1 - sg(mu)``, i.e. from ``N(mu, I)`` (module docstring); needs the net's
            ``prior: true``.
        p_text_only: per-sample probability of masking every frame (no context, text only), so that text-only
            synthesis is in the training distribution.
        mask_fraction: the masked span covers ``U(mask_fraction)`` of the frames (Voicebox: 70-100%).
        duration_*: the duration model's size; ``duration_weight`` scales its loss in the joint objective.
        sampling: the default of synthesis (a :class:`gf.sampling.SampleSpec`'s fields; default midpoint, 16
            steps; e.g. ``{solver: ancestral, steps: 16, temperature: 0.5, time_grid: "sway:-1"}``, F5-TTS's sway
            grid, :mod:`gf.sampling.time_grids`).
        nonfinite: ``"error"`` or ``"skip"`` for a non-finite training loss (:class:`gf.module.GuidedFlowModule`).
        train_time, loss_weighting: the distribution of training times (e.g. ``logit_normal:0:1``, as F5-TTS) and
            the loss weighting (:mod:`gf.training.time_sampling`).
        objective: ``None`` (the CFM loss) or e.g. :class:`gf.training.meanflow.MeanFlowObjective` (few-step
            synthesis with ``solver: meanflow``; the net needs ``two_time: true``).
    """

    sampling_defaults = {"solver": "midpoint", "steps": 16, "guidance": 1.0}

    def __init__(
        self,
        net: nn.Module,
        scheduler: Scheduler | None = None,
        p_uncond: float = 0.2,
        p_text_only: float = 0.1,
        mask_fraction: tuple[float, float] = (0.7, 1.0),
        duration_dim: int = 256,
        duration_layers: int = 4,
        duration_heads: int = 4,
        duration_dropout: float = 0.1,
        duration_weight: float = 1.0,
        optimizer: OptimizerCallable | None = None,
        lr_scheduler: LRSchedulerCallable | None = None,
        data_shape: Sequence[int] | None = None,
        sampling: dict[str, Any] | None = None,
        nonfinite: str = "error",
        compile: bool | dict[str, Any] = False,
        train_time: str = "uniform",
        loss_weighting: str = "none",
        objective: TrainingObjective | None = None,
        p_drop_text: float = 0.0,
        p_drop_prompt: float = 0.0,
        prior_weight: float = 1.0,
        prior_source: bool = False,
    ) -> None:
        super().__init__(net=net, scheduler=scheduler, p_uncond=p_uncond, optimizer=optimizer,
                         lr_scheduler=lr_scheduler, data_shape=data_shape, sampling=sampling, nonfinite=nonfinite,
                         compile=compile, train_time=train_time, loss_weighting=loss_weighting, objective=objective)
        lo, hi = (float(v) for v in mask_fraction)
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError(f"mask_fraction must satisfy 0 < lo <= hi <= 1, got {mask_fraction}")
        if not 0.0 <= p_text_only <= 1.0:
            raise ValueError(f"p_text_only must be in [0, 1], got {p_text_only}")
        self.p_text_only, self.mask_fraction = float(p_text_only), (lo, hi)
        num_phones = int(getattr(net, "num_phones", 0) or net.init_args["num_phones"])
        self.duration = DurationPredictor(num_phones=num_phones, d_model=duration_dim, num_layers=duration_layers,
                                          num_heads=duration_heads, dropout=duration_dropout)
        self.duration_weight = float(duration_weight)
        self.num_phones = num_phones
        self.p_drop = self._check_part_dropout(net, {"text": p_drop_text, "prompt": p_drop_prompt})
        self.prior_weight, self.prior_source = self._check_prior(net, prior_weight, prior_source)

    @staticmethod
    def _check_part_dropout(net: nn.Module, probs: dict[str, float]) -> dict[str, float]:
        """``{part: p}`` of the parts dropped with ``p > 0``; each ``p`` in [0, 1] and a part the net can drop."""
        out = {}
        for part, p in probs.items():
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
                raise ValueError(f"p_drop_{part} must be a probability in [0, 1] (per sample, of dropping the "
                                 f"{part} alone), got {p!r}")
            if p > 0:
                if part not in getattr(net, "condition_parts", ()):
                    raise ValueError(f"p_drop_{part}={p} needs a net whose condition has the part {part!r} "
                                     f"(condition_parts); {type(net).__name__} has "
                                     f"{list(getattr(net, 'condition_parts', ()))}")
                out[part] = float(p)
        return out

    @staticmethod
    def _check_prior(net: nn.Module, weight: float, source: bool) -> tuple[float, bool]:
        """``(prior_weight, prior_source)`` checked: a finite weight >= 0; ``prior_source`` only with a prior net."""
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0.0 <= weight < float("inf"):
            raise ValueError(f"prior_weight must be a finite number >= 0 (the weight of the prior's mel loss), got "
                             f"{weight!r}")
        if weight != 1.0 and not getattr(net, "prior", False):
            raise ValueError(f"prior_weight {weight} weighs the prior's mel loss, but the net has no prior: set "
                             "model.init_args.net.init_args.prior: true (or leave prior_weight at 1.0)")
        if source and not getattr(net, "prior", False):
            raise ValueError("prior_source: true flows from the prior's mean mu, but the net has no prior: set "
                             "model.init_args.net.init_args.prior: true (or prior_source: false)")
        return float(weight), bool(source)

    @property
    def has_prior(self) -> bool:
        """Whether the net predicts a prior mel mean (``VoiceboxNet(prior=True)``)."""
        return bool(getattr(self.net, "prior", False))

    # --- metadata -------------------------------------------------------------------------------------------------
    @property
    def tts_meta(self) -> dict[str, Any] | None:
        """The data's metadata: the DataModule state of the fit or of the checkpoint (``None`` when there is none)."""
        return self.data_state

    def on_fit_start(self) -> None:
        super().on_fit_start()
        if self.data_state:
            self.set_meta(self.data_state)

    def set_meta(self, meta: dict[str, Any]) -> None:
        """Adopt a data module's metadata; the net must have room for its phone vocabulary."""
        n = len(meta["vocab"])
        if n > self.num_phones:
            raise ValueError(f"the data has {n} phone symbols (with PAD and UNK) but the net's num_phones is "
                             f"{self.num_phones}: set model.init_args.net.init_args.num_phones >= {n}")
        n_mels = MelFrontend.from_dict(meta["frontend"]).n_mels
        net_mels = getattr(self.net, "n_mels", None)
        if net_mels is not None and int(net_mels) != n_mels:
            raise ValueError(f"the data's front-end has n_mels={n_mels} but the net has n_mels={net_mels}: set "
                             f"model.init_args.net.init_args.n_mels={n_mels}")
        self.data_state = dict(meta)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_load_checkpoint(checkpoint)
        meta = self.data_state or (checkpoint.get("gf_tts") or {}).get("meta")  # earlier versions' copy
        if meta is not None:
            self.set_meta(meta)

    def _meta(self) -> dict[str, Any]:
        if self.tts_meta is None:
            raise ValueError("this TTSFlowModule has no data metadata: train it with a MelDataModule or load a "
                               "checkpoint written by gf fit")
        return self.tts_meta

    @property
    def frontend(self) -> MelFrontend:
        return MelFrontend.from_dict(self._meta()["frontend"])

    @property
    def vocab(self) -> PhoneVocab:
        return PhoneVocab.from_list(self._meta()["vocab"])

    def _stats(self, like: Tensor) -> tuple[Tensor, Tensor]:
        meta = self._meta()
        mean = torch.as_tensor(meta["mel_mean"], dtype=like.dtype, device=like.device)
        std = torch.as_tensor(meta["mel_std"], dtype=like.dtype, device=like.device)
        return mean, std

    def normalize(self, log_mel: Tensor) -> Tensor:
        mean, std = self._stats(log_mel)
        return (log_mel - mean) / std

    def denormalize(self, mel: Tensor) -> Tensor:
        mean, std = self._stats(mel)
        return mel * std + mean

    # --- training -------------------------------------------------------------------------------------------------
    def _record_shape(self, x1: Tensor) -> None:
        if self.data_shape is None:
            self.data_shape = (int(x1.shape[-1]),)  # mel bins; the number of frames varies

    def tts_condition(self, batch: dict[str, Any], context: Tensor) -> dict[str, Any]:
        """The net's condition for a batch with the given ``context``; the phone sequence only for a net that
        ``needs_phone_sequence`` (an older net's condition is unchanged)."""
        cond = {"phones": batch["phones"], "context": context, "frame_mask": batch["frame_mask"]}
        if getattr(self.net, "needs_phone_sequence", False):
            cond.update(phone_ids=batch["phone_ids"], durations=batch["durations"], phone_mask=batch["phone_mask"])
        return cond

    def draw_part_dropout(self, cond: dict[str, Any], generator: torch.Generator | None = None) -> dict[str, Any]:
        """``cond`` with ``drop_<part>`` ~ Bernoulli(``p_drop_<part>``) per sample for each part with ``p > 0``
        (no draw, and ``cond`` itself, when there is none)."""
        if not self.p_drop:
            return cond
        b, dev = cond["phones"].shape[0], cond["phones"].device
        cond = dict(cond)
        for part, p in self.p_drop.items():  # text first, then prompt: a fixed order of draws
            cond[f"drop_{part}"] = torch.rand(b, device=dev, generator=generator) < p
        return cond

    def prior_loss(self, mu: Tensor, x1: Tensor, frame_mask: Tensor) -> Tensor:
        """``mean ||mu - x1||^2`` over the valid frames and mel bins (Grad-TTS's prior loss, every valid frame)."""
        valid = frame_mask[..., None].to(x1.dtype)
        err = torch.where(frame_mask[..., None], (mu - x1) ** 2, torch.zeros((), dtype=x1.dtype, device=x1.device))
        return err.sum() / (valid.sum() * x1.shape[-1]).clamp(min=1.0)

    def tts_loss_terms(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """The losses of a batch of :class:`datamodules.mel.MelDataModule`: ``flow`` (on the masked frames),
        ``duration`` and, with a prior net, ``prior`` (module docstring)."""
        x1, fm = batch["x"], batch["frame_mask"]
        span = draw_frame_spans(batch["lengths"], x1.shape[1], self.mask_fraction, self.p_text_only, generator)
        span = span & fm
        context = x1 * (~span).unsqueeze(-1).to(x1.dtype)
        cond = self.draw_part_dropout(self.tts_condition(batch, context), generator)
        terms: dict[str, Tensor] = {}
        target = x1
        if self.has_prior:
            mu = self.net.prior_mel(cond)
            terms["prior"] = self.prior_loss(mu, x1, fm)
            if self.prior_source:  # the flow moves the residual z = x1 - sg(mu); the context stays the mel
                target = x1 - mu.detach()
        terms["flow"] = self.loss(target, cond, generator=generator, loss_mask=span.unsqueeze(-1))
        terms["duration"] = self.duration.loss(batch["phone_ids"], batch["durations"], batch["phone_mask"],
                                               generator=generator)
        return terms

    def tts_losses(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """(flow loss on the masked frames, duration loss) of :meth:`tts_loss_terms` (the prior's is there)."""
        terms = self.tts_loss_terms(batch, generator)
        return terms["flow"], terms["duration"]

    def total_loss(self, terms: dict[str, Tensor]) -> Tensor:
        """``flow + duration_weight * duration (+ prior_weight * prior)``: the training objective."""
        loss = terms["flow"] + self.duration_weight * terms["duration"]
        if "prior" in terms:
            loss = loss + self.prior_weight * terms["prior"]
        return loss

    def training_step(self, batch: Any, batch_idx: int) -> Tensor | None:
        self._record_shape(batch["x"])
        terms = self.tts_loss_terms(batch)
        loss = self.guard_loss(self.total_loss(terms), batch, batch_idx)  # non-finite: error or skip
        if not self.skipping_step:
            b = batch["x"].shape[0]
            self.log("train/loss", terms["flow"], prog_bar=True, batch_size=b)
            self.log("train/duration_loss", terms["duration"], prog_bar=True, batch_size=b)
            if "prior" in terms:
                self.log("train/prior_loss", terms["prior"], batch_size=b)
        return loss

    def _eval_losses(self, batch: Any, batch_idx: int) -> tuple[dict[str, Tensor], int]:
        g = torch.Generator(device=batch["x"].device).manual_seed(1234 + batch_idx)
        return self.tts_loss_terms(batch, generator=g), batch["x"].shape[0]

    def _log_eval(self, stage: str, terms: dict[str, Tensor], b: int) -> Tensor:
        self.log(f"{stage}/loss", terms["flow"], prog_bar=stage == "val", batch_size=b, sync_dist=True)
        self.log(f"{stage}/duration_loss", terms["duration"], batch_size=b, sync_dist=True)
        if "prior" in terms:
            self.log(f"{stage}/prior_loss", terms["prior"], batch_size=b, sync_dist=True)
        return terms["flow"]

    def validation_step(self, batch: Any, batch_idx: int) -> Tensor:
        return self._log_eval("val", *self._eval_losses(batch, batch_idx))

    def test_step(self, batch: Any, batch_idx: int) -> Tensor:
        return self._log_eval("test", *self._eval_losses(batch, batch_idx))

    def predict_step(self, batch: Any, batch_idx: int) -> dict[str, Any]:
        """Text-only synthesis of a batch's phone sequences (durations predicted), with the module's ``sampling``."""
        ids = [row[m].tolist() for row, m in zip(batch["phone_ids"], batch["phone_mask"])]
        out = self.synthesize(ids)
        return {"mels": out.mels, "durations": out.durations, "nfe": out.nfe, "id": batch.get("id")}

    # --- synthesis ------------------------------------------------------------------------------------------------
    def velocity(self, t: Tensor, x: Tensor, cond: Any, guidance) -> Tensor:
        """The guided field; at ``w = 0`` the null forward keeps the padding mask (``net(t, x, None)`` would not).

        A schedule is read at ``t`` first (:func:`gf.guidance.schedules.weight_at`), so ``w(t) = 0`` keeps the mask too.
        """
        if isinstance(guidance, GuidanceSchedule):
            guidance = weight_at(guidance, t)
        if isinstance(cond, dict) and isinstance(guidance, (int, float)) and float(guidance) == 0.0:
            null = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
            return self.net(t, x, cond, null_mask=null)
        return super().velocity(t, x, cond, guidance)

    def phone_ids(self, phones: Sequence[str]) -> list[int]:
        """Phone symbols to ids of the training vocabulary (unknown symbols -> UNK, with a warning)."""
        vocab = self.vocab
        ids = vocab.encode(list(phones))
        unknown = sorted({p for p, i in zip(phones, ids) if i == vocab.UNK})
        if unknown:
            warnings.warn(f"phones {unknown} are not in the training vocabulary; they are read as UNK", stacklevel=2)
        return ids

    @torch.no_grad()
    def predict_durations(self, phone_ids: list[list[int]], prompts: Sequence[Prompt | None] | None = None,
                          scale: float = 1.0) -> list[list[int]]:
        """Frame durations of each full sequence (prompt phones, then text phones); the prompt's are kept."""
        prompts = list(prompts) if prompts is not None else [None] * len(phone_ids)
        dev = next(self.parameters()).device
        full = [(p.phone_ids if p is not None else []) + list(ids) for ids, p in zip(phone_ids, prompts)]
        P = max(len(f) for f in full)
        ids = torch.zeros(len(full), P, dtype=torch.long, device=dev)
        mask = torch.zeros(len(full), P, dtype=torch.bool, device=dev)
        known = torch.zeros_like(mask)
        kd = torch.zeros(len(full), P, dtype=torch.long, device=dev)
        for b, (f, p) in enumerate(zip(full, prompts)):
            ids[b, :len(f)] = torch.tensor(f, dtype=torch.long)
            mask[b, :len(f)] = True
            if p is not None and p.durations:
                kd[b, :len(p.durations)] = torch.tensor(p.durations, dtype=torch.long)
                known[b, :len(p.durations)] = True
        was = self.duration.training
        self.duration.eval()
        d = self.duration.predict(ids, mask, known_durations=kd, known=known, scale=scale)
        self.duration.train(was)
        return [d[b, :len(f)].tolist() for b, f in enumerate(full)]

    @torch.no_grad()
    def resolve_spec(self, spec=None, **changes):
        """:meth:`GuidedFlowModule.resolve_spec`, refusing ``clip_x1`` under ``prior_source``: there the flow's
        ``x1`` prediction is the residual ``x1 - mu``, so clipping it would not bound the mel."""
        from gf.sampling import reads

        spec = super().resolve_spec(spec, **changes)
        if self.prior_source and "clip_x1" in reads(spec.solver) and spec.clip_x1 is not None:
            raise ValueError(f"clip_x1 {spec.clip_x1} clips the flow's x1 prediction, which with prior_source: true is "
                             "the residual x1 - mu, not the mel: sample this model without --clip-x1")
        return spec

    @torch.no_grad()  # synthesis returns data: no autograd on mu, the prompt or the durations
    def synthesize(self, phone_ids: list[list[int]], prompts: Sequence[Prompt | None] | None = None,
                   guidance=None, steps: int | None = None, solver: str | None = None,
                   generator: torch.Generator | None = None, durations: list[list[int]] | None = None,
                   duration_scale: float = 1.0, noise_std: float | None = None,
                   spec=None) -> SynthesisOutput:
        """Mels for ``phone_ids`` (one list of text phone ids per utterance), continuing ``prompts`` where given.

        With ``prior_source`` the flow samples the residual ``z`` from ``N(0, noise_std^2 I)`` and the mel is
        ``mu + z`` (module docstring). Durations are predicted unless ``durations`` (of the full sequences, prompt phones first) are given.
        ``spec`` (a :class:`gf.evaluation.SampleSpec`; default :meth:`default_spec`) says how to sample; ``guidance``,
        ``steps``, ``solver`` and ``noise_std`` replace its fields. The noise (starting and injected) comes from
        ``generator``. Returns normalized mels of whole utterances (prompt frames first, copied from the prompt).
        """
        spec = self.resolve_spec(spec, guidance=guidance, steps=steps, solver=solver, noise_std=noise_std)
        prompts = list(prompts) if prompts is not None else [None] * len(phone_ids)
        if len(prompts) != len(phone_ids):
            raise ValueError(f"{len(phone_ids)} texts but {len(prompts)} prompts")
        start = time.perf_counter()
        if durations is None:
            durations = self.predict_durations(phone_ids, prompts, scale=duration_scale)
        p = next(self.parameters())
        dev, dt = p.device, p.dtype
        M = int(self.net.n_mels) if hasattr(self.net, "n_mels") else self.frontend.n_mels
        full = [(pr.phone_ids if pr is not None else []) + list(ids) for ids, pr in zip(phone_ids, prompts)]
        lengths = [max(int(sum(d)), 1) for d in durations]
        T = max(lengths)
        B = len(full)
        phones = torch.zeros(B, T, dtype=torch.long, device=dev)
        context = torch.zeros(B, T, M, dtype=dt, device=dev)
        fm = torch.zeros(B, T, dtype=torch.bool, device=dev)
        prompt_frames = []
        for b, (f, d, pr) in enumerate(zip(full, durations, prompts)):
            if len(f) != len(d):
                raise ValueError(f"utterance {b}: {len(f)} phones but {len(d)} durations")
            seq = torch.repeat_interleave(torch.tensor(f, dtype=torch.long), torch.tensor(d, dtype=torch.long))
            phones[b, :len(seq)] = seq.to(dev)
            fm[b, :lengths[b]] = True
            tp = 0
            if pr is not None:
                tp = pr.mel.shape[0]
                context[b, :tp] = pr.mel.to(device=dev, dtype=dt)
            prompt_frames.append(tp)
        cond = {"phones": phones, "context": context, "frame_mask": fm}
        if getattr(self.net, "needs_phone_sequence", False):
            cond.update(self._sequence_condition(full, durations, dev))
        g_dev = generator.device if generator is not None else dev
        x0 = spec.noise_std * torch.randn((B, T, M), device=g_dev, dtype=dt, generator=generator).to(dev)
        gen = generator
        if generator is not None and generator.device != x0.device:  # injected noise on the model's device, seeded
            seed = int(torch.randint(0, 2**62, (1,), generator=generator))  # by the caller's generator
            gen = torch.Generator(device=x0.device).manual_seed(seed)
        x = self.sample(cond=cond, spec=spec, x0=x0, generator=gen)
        if self.prior_source:  # the flow sampled the residual z = x1 - mu
            x = x + self.net.prior_mel(cond).to(x.dtype)
        mels = []
        for b in range(B):
            m = x[b, :lengths[b]].clone()
            if prompt_frames[b]:
                m[:prompt_frames[b]] = context[b, :prompt_frames[b]]
            mels.append(m)
        seconds = time.perf_counter() - start
        return SynthesisOutput(mels=mels, prompt_frames=prompt_frames, durations=[list(map(int, d)) for d in durations],
                               nfe=int(self.last_nfe or 0), seconds=seconds)

    @staticmethod
    def _sequence_condition(full: list[list[int]], durations: list[list[int]], dev) -> dict[str, Tensor]:
        """``phone_ids``, ``durations`` and ``phone_mask`` (B, P) of the full sequences (prompt phones first)."""
        P = max(max((len(f) for f in full), default=0), 1)
        ids = torch.zeros(len(full), P, dtype=torch.long, device=dev)
        dur = torch.zeros_like(ids)
        for b, (f, d) in enumerate(zip(full, durations)):
            ids[b, :len(f)] = torch.tensor(f, dtype=torch.long)
            dur[b, :len(d)] = torch.tensor([int(v) for v in d], dtype=torch.long)
        mask = torch.arange(P, device=dev)[None, :] < torch.tensor([len(f) for f in full], device=dev)[:, None]
        return {"phone_ids": ids, "durations": dur, "phone_mask": mask}
