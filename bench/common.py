"""Shared by the benchmarks: the nets of the shipped configs, example batches, the machine, interleaved timing.

Every benchmark measures its variants side by side in one run (:func:`timing.interleaved`: A, B, A, B, ...
after warm-up, medians) and records the machine it ran on (:func:`machine`) with every table.
"""

from __future__ import annotations

import datetime
import functools
import importlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results"

#: name -> (config, what). The RL "dd" net is Decision Diffuser's size (configs/d4rl/hopper_medium_flow.yaml).
CONFIGS = {
    "mnist": ROOT / "configs/mnist_fmot.yaml",
    "rl_cpu": ROOT / "configs/d4rl/hopper_medium_flow_cpu.yaml",
    "rl_dd": ROOT / "configs/d4rl/hopper_medium_flow.yaml",
    "tts": ROOT / "configs/tts/espeak_cpu.yaml",
    "imagenet64": ROOT / "configs/imagenet64_fmot.yaml",
}
#: sampling batch sizes per net: batch 1 and the task's own batch (RL: 20 plans; MNIST: 64; TTS: 8 utterances)
DEFAULT_BATCHES = {"mnist": [1, 64], "rl_cpu": [1, 20], "rl_dd": [1, 20], "tts": [1, 8], "imagenet64": [1, 64]}
TTS_FRAMES = 256  # frames per utterance (configs/tts/espeak_cpu.yaml's max_frames, ~4 s)


def set_threads(n: int) -> None:
    torch.set_num_threads(int(n))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set (a second benchmark in the same process)
        pass


def resolved_config(name_or_path: str | Path) -> dict[str, Any]:
    """A shipped config with its ``${...}`` interpolations resolved (OmegaConf, as ``gf``'s ``omegaconf+`` mode)."""
    from omegaconf import OmegaConf

    path = CONFIGS.get(str(name_or_path), Path(name_or_path))
    return OmegaConf.to_container(OmegaConf.create(yaml.safe_load(Path(path).read_text())), resolve=True)


def _import(path: str):
    mod, _, name = path.rpartition(".")
    return getattr(importlib.import_module(mod), name)


def instantiate(spec: Any, factories: tuple[str, ...] = ("optimizer", "lr_scheduler")) -> Any:
    """``{"class_path", "init_args"}`` -> object (recursively); the ``factories`` keys become partials, as the CLI."""
    if isinstance(spec, dict) and "class_path" in spec:
        args = {}
        for k, v in (spec.get("init_args") or {}).items():
            if k in factories and isinstance(v, dict) and "class_path" in v:
                args[k] = functools.partial(_import(v["class_path"]), **(v.get("init_args") or {}))
            else:
                args[k] = instantiate(v, factories)
        return _import(spec["class_path"])(**args)
    if isinstance(spec, list):
        return [instantiate(v, factories) for v in spec]
    return spec


def build_module(name: str, device: str | torch.device = "cpu", seed: int = 0):
    """The LightningModule of a shipped config (untrained weights: sampling cost does not depend on them)."""
    torch.manual_seed(seed)
    cfg = resolved_config(name)
    return instantiate(cfg["model"]).to(device)


def example(name: str, module, batch: int, device: str | torch.device = "cpu", seed: int = 0) -> dict[str, Any]:
    """``sample()`` keyword arguments for a batch of ``batch`` conditions of net ``name`` (cond, shape, known)."""
    g = torch.Generator().manual_seed(seed)
    if name in ("mnist", "imagenet64"):
        n_cls = module.net.class_embed.num_classes
        cond = torch.randint(0, n_cls, (batch,), generator=g)
        net = module.net
        return {"cond": cond.to(device), "shape": (net.in_channels, net.image_size, net.image_size)}
    if name.startswith("rl"):
        from tasks.rl.module import first_state_known

        net = module.net
        states = torch.randn(batch, net.horizon, net.transition_dim, generator=g)
        return {"cond": torch.rand(batch, 1, generator=g).to(device), "shape": (net.horizon, net.transition_dim),
                "known": first_state_known(states.to(device))}
    if name == "tts":
        net, T = module.net, TTS_FRAMES
        phones = torch.randint(0, net.num_phones, (batch, T), generator=g)
        ctx = torch.randn(batch, T, net.n_mels, generator=g)
        ctx[:, T // 4:] = 0.0  # a 1 s prompt, the rest to generate
        mask = torch.ones(batch, T, dtype=torch.bool)
        if batch > 1:  # padded batch: the last utterance is 3/4 long
            mask[-1, 3 * T // 4:] = False
        cond = {"phones": phones.to(device), "context": ctx.to(device), "frame_mask": mask.to(device)}
        return {"cond": cond, "shape": (T, net.n_mels)}
    raise KeyError(name)


def stacked_inputs(module, kw: dict[str, Any], device) -> tuple:
    """``(t2, x2, cond2, null_mask)``: the 2B batch that one guided evaluation feeds the net."""
    from gf.guidance import stack_conditions

    b = kw["cond"].shape[0] if isinstance(kw["cond"], torch.Tensor) else kw["cond"]["phones"].shape[0]
    x = torch.randn((b, *kw["shape"]), device=device)
    null = torch.zeros(2 * b, dtype=torch.bool, device=device)
    null[b:] = True
    return torch.tensor(0.5, device=device), torch.cat([x, x]), stack_conditions(kw["cond"]), null


def sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def machine(threads: int | None = None, device: str | torch.device = "cpu") -> dict[str, Any]:
    """What the figures were measured on: CPU model, cores, torch threads, load, GPU, versions, date."""
    cpu = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        cpu = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), cpu)
    except (OSError, subprocess.SubprocessError):
        pass
    info = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": threads if threads is not None else torch.get_num_threads(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "device": str(device),
    }
    if torch.device(device).type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def write_results(rows: list[dict], prefix: str | Path, meta: dict[str, Any], columns=None, floatfmt=".3f") -> str:
    """Print the table, write ``{prefix}.csv/.json`` (rows) and ``{prefix}_machine.json``; returns the table."""
    from gf.evaluation.table import format_table, write_table

    table = format_table(rows, columns, floatfmt=floatfmt)
    print(table)
    print(json.dumps(meta))
    write_table(rows, prefix)
    Path(str(prefix) + "_machine.json").write_text(json.dumps(meta, indent=2))
    return table


def batch_size_of(batch) -> int:
    """The number of samples in a training batch of any layout ``gf`` accepts (:func:`gf.module.unpack_batch`)."""
    from gf.module import unpack_batch

    return int(unpack_batch(batch)[0].shape[0])


def parse_batches(spec: str | None, default: dict[str, list[int]]) -> dict[str, list[int]]:
    """``default`` with the nets named in ``spec`` ("mnist:1,4;tts:1") given those batch sizes instead."""
    batches = dict(default)
    for part in (spec or "").split(";"):
        if part.strip():
            name, sizes = part.split(":")
            batches[name.strip()] = [int(v) for v in sizes.split(",")]
    return batches
