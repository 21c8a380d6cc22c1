"""Does the machine have what the config's trainer asks for? Checked before any model or Trainer is built.

Lightning's own answer to ``accelerator: gpu`` on a machine without one is a traceback ending in
``MisconfigurationException: No supported gpu backend found!``, after the model was built; a ``num_nodes > 1``
config started by hand waits forever for the other nodes. :func:`check_hardware` instead raises a
:class:`gf.errors.GFError` whose one line says what the config wants (accelerator, devices x nodes, strategy,
precision, global batch) and the exact overrides that run it on the machine at hand.
"""

from __future__ import annotations

import os
import sys
from typing import Any, Sequence

from gf.errors import GFError
from gf.precision import cpu_native_bf16  # re-exported

__all__ = ["check_hardware", "wanted_devices", "available_gpus", "cpu_native_bf16"]

#: environment variables a multi-node launcher sets (torchrun, SLURM, Lightning's own launcher, LSF, Open MPI)
LAUNCHER_ENV = ("WORLD_SIZE", "SLURM_NTASKS", "NODE_RANK", "LOCAL_RANK", "MASTER_ADDR", "LSB_JOBID",
                "OMPI_COMM_WORLD_SIZE")
GPU_ACCELERATORS = ("gpu", "cuda", "mps")


def available_gpus(accelerator: str) -> int:
    """How many devices of ``accelerator`` (``gpu``/``cuda``: CUDA GPUs; ``mps``: Apple's, 0 or 1) are visible."""
    import torch

    if accelerator in ("gpu", "cuda") and torch.cuda.is_available():
        return torch.cuda.device_count()
    mps = getattr(torch.backends, "mps", None)
    if accelerator in ("gpu", "mps") and mps is not None and mps.is_available():
        return 1
    return 0


def wanted_devices(devices: Any) -> tuple[int | None, int]:
    """``(number of devices, lowest count that has them)`` for a Trainer ``devices`` value.

    ``"auto"``/``-1`` ask for all (``None``, at least 1); ``8`` or ``"8"`` for 8; ``[0, 3]`` or ``"0,3"`` for those
    indices, which need ``max + 1`` devices.
    """
    if devices is None or devices == "auto" or devices == -1 or devices == "-1":
        return None, 1
    if isinstance(devices, str):
        text = devices.strip()
        if "," in text:
            devices = [int(v) for v in text.split(",") if v.strip()]
        else:
            devices = int(text)
    if isinstance(devices, (list, tuple)):
        ids = [int(v) for v in devices]
        return len(ids), (max(ids) + 1 if ids else 0)
    return int(devices), int(devices)


def _get(cfg: Any, *keys: str, default: Any = None) -> Any:
    for key in keys:
        if cfg is None:
            return default
        cfg = cfg.get(key) if hasattr(cfg, "get") else getattr(cfg, key, None)
    return default if cfg is None else cfg


def _flags(pairs: Sequence[tuple[str, Any]]) -> str:
    return " ".join(f"--{k} {v}" for k, v in pairs)


def check_hardware(config: Any, subcommand: str = "fit", config_files: Sequence[str] = ()) -> None:
    """Raise :class:`GFError` when the config's ``trainer`` needs GPUs or nodes this machine does not have.

    ``config`` is the parsed config of one subcommand (``trainer``, ``data`` keys); ``config_files`` name it.
    """
    trainer = _get(config, "trainer")
    accelerator = _get(trainer, "accelerator", default="auto")
    if not isinstance(accelerator, str):  # an Accelerator object: Lightning checks it
        return
    accelerator = accelerator.lower()
    devices = _get(trainer, "devices", default="auto")
    nodes = int(_get(trainer, "num_nodes", default=1))
    strategy = _get(trainer, "strategy", default="auto")
    strategy = strategy if isinstance(strategy, str) else type(strategy).__name__
    precision = _get(trainer, "precision", default=None)
    accumulate = _get(trainer, "accumulate_grad_batches", default=1)
    batch = _get(config, "data", "init_args", "batch_size")
    try:
        n_wanted, n_needed = wanted_devices(devices)
    except (TypeError, ValueError):
        return  # Lightning reports a malformed devices value itself
    where = ", ".join(map(str, config_files)) or "the config"
    cmd = f"gf {subcommand}" + "".join(f" -c {f}" for f in config_files)
    n_dev = n_wanted if n_wanted is not None else 1
    wants = (f"trainer.accelerator={accelerator}, trainer.devices={devices} x trainer.num_nodes={nodes} "
             f"(strategy {strategy}, precision {precision}")
    if isinstance(batch, int) and isinstance(accumulate, int):
        acc = f" x {accumulate} accumulated" if accumulate > 1 else ""
        wants += f", global batch {n_dev * nodes} x {batch}{acc} = {n_dev * nodes * batch * accumulate}"
    wants += ")"

    if accelerator in GPU_ACCELERATORS:
        have = available_gpus(accelerator)
        if have < n_needed:
            smoke = [("trainer.accelerator", "cpu"), ("trainer.devices", 1), ("trainer.strategy", "auto"),
                     ("trainer.precision", "32-true")] + ([("trainer.num_nodes", 1)] if nodes > 1 else [])
            if isinstance(batch, int):
                smoke.append(("data.init_args.batch_size", min(batch, 8)))
            smoke.append(("trainer.max_steps", 20))
            here = f"for a smoke test on this CPU: {cmd} {_flags(smoke)}"
            if have > 0:
                total = n_dev * nodes * (accumulate if isinstance(accumulate, int) else 1)
                keep = [("trainer.devices", have), ("trainer.num_nodes", 1)]
                if have == 1:
                    keep.append(("trainer.strategy", "auto"))
                if total % have == 0:
                    keep.append(("trainer.accumulate_grad_batches", total // have))
                here = (f"to train the same global batch on the {have} GPU(s) here: {cmd} {_flags(keep)}; " + here)
            found = "no CUDA GPU" if have == 0 else f"only {have} {accelerator.upper()} device(s)"
            raise GFError(
                f"{where} wants {wants}, but this machine has {found}; {here}; on {n_dev} GPU(s) x {nodes} "
                f"node(s) run it as is (several nodes: torchrun or sbatch, see docs/scale.md, 'Training on many "
                f"nodes')"
            )
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and available_gpus("gpu") == 0)
    if on_cpu and str(precision).startswith("bf16") and cpu_native_bf16() is False:
        fp32 = _flags([("trainer.precision", "32-true")])
        print(f"{cmd}: trainer.precision={precision} on a CPU without bf16 arithmetic (no avx512_bf16/amx_bf16 "
              f"in /proc/cpuinfo): bf16 is emulated and may be slower than fp32; {fp32} trains in fp32",
              file=sys.stderr)
    if nodes > 1 and not any(os.environ.get(v) for v in LAUNCHER_ENV):
        raise GFError(
            f"{where} wants {wants}, but this process was not started by a multi-node launcher (no WORLD_SIZE, "
            f"SLURM_NTASKS, ...), so it would wait forever for the other {nodes - 1} node(s); start one process "
            f"per node with torchrun --nnodes {nodes} or sbatch/srun (see docs/scale.md), or run on this machine "
            f"alone with {_flags([('trainer.num_nodes', 1)])}"
            + (f" --trainer.accumulate_grad_batches {nodes * accumulate}" if isinstance(accumulate, int) else "")
            + " (the same global batch)"
        )
