"""Markdown tables of the latest benchmark results (for bench/README.md): ``python bench/report.py [--prefix gpu-]``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"

TABLES = {
    "sampler_overhead": ["net", "batch", "nfe", "fwd_2b_ms", "overhead_ms_per_nfe", "overhead_ms_per_nfe_legacy",
                         "net_nograd_vs_inference", "ratio",
                         "ratio_nograd", "ratio_legacy", "ratio_field", "direct_ratio", "ops_per_nfe_sample",
                         "ops_per_nfe_sample_legacy", "ops_per_nfe_sample_field", "sync_free"],
    "fast_paths": ["net", "phase", "batch", "variant", "ms", "speedup", "compile_s", "rel_err"],
    "guidance_forward": ["net", "batch", "gflop_b", "batched_ms", "two_pass_ms", "speedup_batched", "auto",
                         "auto_vs_best", "max_abs_diff"],
    "train_overhead": ["config", "batch", "bare_steps_s", "fit_steps_s", "fit_min_steps_s", "ratio", "ratio_min",
                       "callbacks_ratio", "overhead_ms_per_step", "events_pct", "ratio_with_events", "status"],
    "train_overhead_tiny": ["config", "bare_steps_s", "fit_steps_s", "fit_min_steps_s", "overhead_ms_per_step",
                            "overhead_min_ms_per_step"],
    "train_overhead_events": ["config", "event", "every_n_steps", "cpu_s", "wall_s", "amortised_pct", "status"],
    "data_headroom": ["loader", "datamodule", "batch", "num_workers", "loader_samples_s", "train_samples_s", "headroom",
                      "source"],
    "imagenet64_throughput": ["batch_per_device", "precision", "params_M", "img_s", "step_s", "peak_alloc_GiB",
                              "peak_reserved_GiB", "status"],
    "scaling": ["net", "curve", "batch", "nfe", "ms", "ms_per_sample", "ms_per_nfe", "samples_s"],
}


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if v == 0 or 0.001 <= abs(v) < 10:
            return f"{v:.3f}"
        if 10 <= abs(v) < 1e4:
            return f"{v:.1f}"
        return f"{v:.3g}"
    return str(v)


def table(rows: list[dict], cols: list[str]) -> str:
    cols = [c for c in cols if any(c in r for r in rows)]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--prefix", default="")
    a = p.parse_args()
    for name, cols in TABLES.items():
        path = RESULTS / f"{a.prefix}{name}.json"
        if not path.is_file():
            continue
        rows = json.loads(path.read_text())
        tiny = RESULTS / f"{a.prefix}train_overhead_tiny.json"
        if name == "train_overhead" and tiny.is_file():  # the decomposed ratio: real bare step + tiny-net overhead
            over = {r["config"]: r for r in json.loads(tiny.read_text())}
            for r in rows:
                t = over.get(r.get("config"))
                if t and r.get("bare_steps_s"):
                    step = 1.0 / r["bare_steps_s"]
                    r["ratio_decomposed"] = step / (step + t["overhead_ms_per_step"] / 1e3)
                    r["ratio_min_decomposed"] = step / (step + t["overhead_min_ms_per_step"] / 1e3)
            cols = cols + ["ratio_decomposed", "ratio_min_decomposed"]
        mpath = RESULTS / f"{a.prefix}{name}_machine.json"
        meta = json.loads(mpath.read_text()) if mpath.is_file() else {}
        print(f"### {a.prefix}{name}\n")
        if meta:
            dev = meta.get("gpu") or f"{meta.get('cpu')} ({meta.get('cores')} cores)"
            print(f"{dev}, {meta.get('torch_threads')} torch thread(s), load avg {meta.get('load_avg_1m')} at the end, "
                  f"torch {meta.get('torch')}, {meta.get('date')}\n")
        print(table(rows, cols) + "\n")


if __name__ == "__main__":
    main()
