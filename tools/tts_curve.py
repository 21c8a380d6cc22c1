"""The TTS learning curve: ``val/wer`` (``tasks.tts.callbacks.WERCallback``) and the losses against the step.

Reads the TensorBoard event files of a ``gf fit`` run (``RUN/logs/version_*``), writes ``{out}.csv``/``.json`` (one
row per logged step of ``val/wer``, with the floor, the nearest losses and ``train_wall_min``, the minutes of
training up to that step (:func:`train_wall_minutes`)) and ``{out}.png``.
``--eval-rows`` adds ``gf evaluate --task tts`` tables of the run's checkpoints (each row's ``step`` and ``wer``) as a
second curve, e.g. more validation utterances at every saved step.

    python tools/tts_curve.py --run runs/tts/espeak_cpu --out results/tts/learning_curve \
        --eval-rows results/tts/val/text-only_steps_a.json results/tts/val/text-only_steps_b.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

TAGS = ("val/wer", "val/wer_floor", "val/loss", "val/duration_loss", "train/loss")


def load_versions(run: Path) -> list:
    """The loaded TensorBoard event accumulators of ``run/logs/version_*``, oldest first."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    versions = sorted((run / "logs").glob("version_*"), key=lambda p: int(p.name.split("_")[-1]))
    if not versions:
        raise FileNotFoundError(f"{run}/logs: no version_* folders of TensorBoard events (is {run} a gf fit run?)")
    accs = [EventAccumulator(str(v), size_guidance={"scalars": 0}) for v in versions]
    for acc in accs:
        acc.Reload()
    return accs


def read_scalars(run: Path, versions: list | None = None) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` of every version folder under ``run/logs`` (later versions win a step);
    ``versions``: :func:`load_versions` of ``run``, when the caller has them already."""
    out: dict[str, dict[int, float]] = {t: {} for t in TAGS}
    for acc in versions if versions is not None else load_versions(run):
        have = set(acc.Tags().get("scalars", []))
        for tag in TAGS:
            if tag in have:
                for e in acc.Scalars(tag):
                    out[tag][int(e.step)] = float(e.value)
    return {t: sorted(d.items()) for t, d in out.items()}


def train_wall_minutes(run: Path, versions: list | None = None) -> list[tuple[int, float]]:
    """``[(step, minutes of training up to that step), ...]`` from the wall times of the ``train/loss`` events.

    Each version folder (a fit, or a resumed fit) counts from its own first ``train/loss`` event, and the versions add
    up, so the time between a fit and its resumption is not counted (nor the few steps before a fit's first log).
    ``versions``: :func:`load_versions` of ``run``, when the caller has them already."""
    out: list[tuple[int, float]] = []
    done = 0.0
    for acc in versions if versions is not None else load_versions(run):
        if "train/loss" not in acc.Tags().get("scalars", []):
            continue
        events = sorted(acc.Scalars("train/loss"), key=lambda e: e.step)
        first = events[0].wall_time
        out += [(int(e.step), done + (e.wall_time - first) / 60.0) for e in events]
        done += (events[-1].wall_time - first) / 60.0
    return out


def wall_at(wall: list[tuple[int, float]], step: int) -> float | None:
    """The training minutes at the last ``train/loss`` log at or before ``step`` (``None`` before the first)."""
    before = [m for s, m in wall if s <= step]
    return before[-1] if before else None


def nearest(series: list[tuple[int, float]], step: int) -> float | None:
    return min(series, key=lambda sv: abs(sv[0] - step))[1] if series else None


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="the gf fit run folder (trainer.default_root_dir)")
    p.add_argument("--out", required=True, help="output prefix: {out}.csv, {out}.json, {out}.png")
    p.add_argument("--eval-rows", nargs="*", default=[], help="gf evaluate --task tts tables (.json) of checkpoints")
    args = p.parse_args(argv)
    from gf.evaluation.table import format_table, write_table

    versions = load_versions(Path(args.run))  # each event folder read once, for the values and the wall times
    s = read_scalars(Path(args.run), versions)
    if not s["val/wer"]:
        raise SystemExit(f"{args.run}: no val/wer scalars (the run needs tasks.tts.callbacks.WERCallback)")
    floor = s["val/wer_floor"][0][1] if s["val/wer_floor"] else None
    wall = train_wall_minutes(Path(args.run), versions)
    rows = [{"source": "WERCallback", "step": step, "val_wer": wer, "val_wer_floor": floor,
             "val_loss": nearest(s["val/loss"], step), "train_loss": nearest(s["train/loss"], step),
             "train_wall_min": wall_at(wall, step)}
            for step, wer in s["val/wer"]]
    evals = []
    for path in args.eval_rows:
        for r in json.loads(Path(path).read_text()):
            if r.get("step") is None:
                raise SystemExit(f"{path}: a row has no 'step' (tables of gf evaluate --task tts record it)")
            evals.append({"source": f"gf evaluate ({r['n']} {r['split']} utterances, {r['solver']} NFE {r['nfe']}, "
                                    f"w = {r['w']})", "step": int(r["step"]), "val_wer": r["wer"],
                          "val_wer_floor": r["floor"], "val_loss": nearest(s["val/loss"], int(r["step"])),
                          "train_loss": nearest(s["train/loss"], int(r["step"]))})
    evals.sort(key=lambda r: r["step"])
    write_table(rows + evals, args.out)
    print(format_table(rows + evals, ["source", "step", "val_wer", "val_wer_floor", "val_loss", "train_loss",
                                      "train_wall_min"]))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot([r["step"] for r in rows], [r["val_wer"] for r in rows], "o-", label="val/wer (WERCallback)")
    if floor is not None:
        ax[0].axhline(floor, color="k", lw=0.8, ls=":", label="floor: ground truth -> vocoder -> ASR")
    if evals:
        ax[0].plot([r["step"] for r in evals], [r["val_wer"] for r in evals], "s--", label=evals[0]["source"])
        ax[0].axhline(evals[0]["val_wer_floor"], color="gray", lw=0.8, ls=":", label="its floor")
    ax[0].set_xlabel("training step")
    ax[0].set_ylabel("WER")
    ax[0].legend(fontsize=7)
    for tag, style in (("train/loss", "-"), ("val/loss", "o-")):
        if s[tag]:
            ax[1].plot([a for a, _ in s[tag]], [b for _, b in s[tag]], style, label=tag, ms=3)
    ax[1].set_xlabel("training step")
    ax[1].set_ylabel("flow-matching loss (masked frames)")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(f"{args.out}.png", dpi=120)
    print(f"wrote {args.out}.csv, {args.out}.json, {args.out}.png")


if __name__ == "__main__":
    main()
