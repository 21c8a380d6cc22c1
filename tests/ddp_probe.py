"""Helpers for the multi-process tests (tests/test_multinode.py, tests/test_shards.py).

* :class:`Probe`: a Lightning callback the ``gf fit`` ranks load from ``PYTHONPATH`` (``--trainer.callbacks+=
  ddp_probe.Probe``). Every rank writes ``$GF_PROBE_DIR/rank{R}.pt``: its rank and world size, the batches it
  trained on (epoch, index, ``x``), the number of training batches Lightning was told, its step count, and its
  parameters at the start and at the end of fit.
* :func:`free_port`, :func:`clean_env`, :func:`run_all`: start processes with a scrubbed environment (no
  launcher or cluster variables leak in from the shell that runs pytest) and wait for all of them with a
  timeout, so a hang fails the test instead of blocking the suite.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import torch
from lightning.pytorch import Callback

ROOT = Path(__file__).resolve().parents[1]
#: Variables a launcher or cluster sets; Lightning picks its cluster environment from them.
_LAUNCH_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "GROUP_RANK", "NODE_RANK", "MASTER_ADDR",
                "MASTER_PORT", "TORCHELASTIC_RUN_ID", "PL_GLOBAL_SEED", "PL_SEED_WORKERS")
_LAUNCH_PREFIXES = ("SLURM_", "OMPI_", "PMI_", "PMIX_", "LSB_", "JSM_", "KUBERNETES_")


class Probe(Callback):
    """Records what this rank trained on and its weights (module docstring)."""

    def __init__(self) -> None:
        self.batches: list[tuple[int, int, torch.Tensor]] = []
        self.initial: dict[str, torch.Tensor] = {}

    def on_fit_start(self, trainer, pl_module) -> None:
        self.initial = {k: v.detach().cpu().clone() for k, v in pl_module.state_dict().items()}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        x = batch[0] if isinstance(batch, (list, tuple)) else batch["x"]
        self.batches.append((trainer.current_epoch, batch_idx, x.detach().cpu().clone()))

    def on_fit_end(self, trainer, pl_module) -> None:
        out = Path(os.environ["GF_PROBE_DIR"])
        out.mkdir(parents=True, exist_ok=True)
        torch.save({"rank": trainer.global_rank, "world_size": trainer.world_size, "node_rank": trainer.node_rank,
                    "steps": trainer.global_step, "num_training_batches": trainer.num_training_batches,
                    "cluster_environment": type(trainer.strategy.cluster_environment).__name__,
                    "batches": self.batches, "initial": self.initial,
                    "final": {k: v.detach().cpu().clone() for k, v in pl_module.state_dict().items()}},
                   out / f"rank{trainer.global_rank}.pt")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra: str) -> dict[str, str]:
    """This process's environment without launcher / cluster variables, one thread a process, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in _LAUNCH_VARS and not k.startswith(_LAUNCH_PREFIXES)}
    env.update(PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1", GF_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT / "tests"), str(ROOT), env.get("PYTHONPATH")) if p))
    env.update({k: str(v) for k, v in extra.items()})
    return env


def gf_command(*args) -> list[str]:
    return [sys.executable, "-m", "gf.cli", *map(str, args)]


def run_all(commands: Sequence[tuple[list[str], dict[str, str]]], cwd, timeout: float = 420) -> list[str]:
    """Start every ``(argv, env)`` at once, wait for all (``timeout`` seconds in all), and return their outputs.

    A process that fails kills the others at once (they would wait for it in a collective); a timeout (a hang)
    kills them all. Both fail the test with every process's output (kept in ``cwd/proc{i}.log``).
    """
    logs = [Path(cwd) / f"proc{i}.log" for i in range(len(commands))]
    procs = []
    for (argv, env), log in zip(commands, logs):
        with open(log, "w") as f:
            procs.append(subprocess.Popen(argv, cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT,
                                          start_new_session=True))
    deadline = time.monotonic() + timeout
    hung = failed = False
    try:
        while any(p.poll() is None for p in procs):
            failed = any(p.poll() not in (None, 0) for p in procs)
            hung = time.monotonic() > deadline
            if failed or hung:
                break
            time.sleep(0.5)
    finally:
        for p in procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)  # the process and its children (torchrun's ranks)
                except ProcessLookupError:
                    pass
                p.wait()
    outs = [log.read_text(errors="replace") for log in logs]
    report = "\n".join(f"--- process {i} (exit {p.returncode}):\n{o[-6000:]}"
                       for i, (p, o) in enumerate(zip(procs, outs)))
    if hung:
        raise AssertionError(f"timed out after {timeout} s (a hang?):\n{report}")
    if any(p.returncode != 0 for p in procs):
        raise AssertionError(f"a process failed:\n{report}")
    return outs


def load_ranks(probe_dir: Path, world_size: int) -> list[dict]:
    files = sorted(Path(probe_dir).glob("rank*.pt"))
    assert [f.name for f in files] == [f"rank{r}.pt" for r in range(world_size)], files
    return [torch.load(f, weights_only=False) for f in files]


def assert_same_weights(ranks: list[dict]) -> None:
    """Every rank ends with rank 0's parameters, and training changed them."""
    ref = ranks[0]["final"]
    assert any(not torch.equal(ref[k], ranks[0]["initial"][k]) for k in ref), "training did not change the weights"
    for r in ranks[1:]:
        assert r["final"].keys() == ref.keys()
        for k in ref:
            assert torch.equal(r["final"][k], ref[k]), f"rank {r['rank']} differs from rank 0 in {k}"
