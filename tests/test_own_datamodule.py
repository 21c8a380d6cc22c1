"""The "Your own data" example of docs/extending.md, as a user would run it: a package ``mypkg`` of their own (a DataModule
with dict batches and a dict condition, a net that reads it, a task plugin), trained with ``gf fit -c my.yaml``
and evaluated with ``gf evaluate --task``, both as ``mypkg.tasks:MyTask`` and through a ``gf.tasks`` entry point.

The files below are that guide's code verbatim (the guide is written from these strings).
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

DATA_PY = '''\
"""mypkg/data.py: 2-D points around a circle; the condition is a label (which third) and a radius."""
import math

import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, Dataset


class Points(Dataset):
    def __init__(self, n: int, seed: int):
        g = torch.Generator().manual_seed(seed)
        self.label = torch.randint(0, 3, (n,), generator=g)
        self.radius = 0.5 + torch.rand(n, 1, generator=g)
        angle = 2 * math.pi * self.label / 3
        direction = torch.stack([angle.cos(), angle.sin()], dim=1)
        self.x = self.radius * direction + 0.05 * torch.randn(n, 2, generator=g)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        # one sample: {"x": tensor, "cond": tensor or dict of tensors}; the DataLoader stacks them
        return {"x": self.x[i], "cond": {"label": self.label[i], "radius": self.radius[i]}}


class MyDataModule(LightningDataModule):
    def __init__(self, num_train: int = 4096, batch_size: int = 128, seed: int = 0):
        super().__init__()
        self.save_hyperparameters()  # the checkpoint records the data it was trained on

    def setup(self, stage=None):
        self.train_set = Points(self.hparams.num_train, self.hparams.seed)
        self.val_set = Points(512, self.hparams.seed + 1)

    def train_dataloader(self):
        return DataLoader(self.train_set, batch_size=self.hparams.batch_size, shuffle=True, drop_last=True)

    def val_dataloader(self):
        return DataLoader(self.val_set, batch_size=self.hparams.batch_size)
'''

NET_PY = '''\
"""mypkg/net.py: a velocity net that reads the dict condition; null_mask marks the samples to train unconditioned."""
import torch
from torch import nn

from gf.nets import VelocityNet


class MyNet(VelocityNet):
    def __init__(self, num_labels: int = 3, width: int = 64):
        super().__init__()
        self.label = nn.Embedding(num_labels, width)
        self.radius = nn.Linear(1, width)
        self.null = nn.Parameter(torch.zeros(width))  # the learned null condition
        self.inp = nn.Linear(3, width)
        self.out = nn.Sequential(nn.SiLU(), nn.Linear(width, width), nn.SiLU(), nn.Linear(width, 2))

    def forward(self, t, x, cond=None, null_mask=None):
        t = self.batch_time(t, x)  # (B,)
        h = self.inp(torch.cat([x, t[:, None]], dim=1))
        if cond is None:  # no condition at all (unconditional sampling, or w = 0)
            c = self.null.expand(x.shape[0], -1)
        else:
            c = self.label(cond["label"]) + self.radius(cond["radius"])
            if null_mask is not None:  # these samples get the null condition (p_uncond; guidance's null half)
                c = torch.where(null_mask[:, None], self.null, c)
        return self.out(h + c)
'''

TASKS_PY = '''\
"""mypkg/tasks.py: gf evaluate --task mytask: the mean radius of samples for a given radius, per guidance weight."""
import torch

from gf.evaluation.task import Cell, EvaluationTask
from gf.parsing import positive_int


class MyTask(EvaluationTask):
    name = "mytask"
    description = "mean radius of the samples conditioned on --radius, for each guidance weight"
    guidance_default = [1.0, 2.0]
    columns = ["guidance", "nfe", "mean_radius", "reused"]

    @classmethod
    def add_task_arguments(cls, parser):
        parser.add_argument("--radius", type=float, default=1.0)
        parser.add_argument("--num-samples", type=positive_int, default=300)

    def cells(self):
        for specs in self.sweeps():  # each sampler setting under every --guidance weight
            yield Cell(specs, {"radius": self.args.radius, "num_samples": self.args.num_samples})

    def measure(self, cell):
        if not self.ctx.is_main:  # one process samples; under torchrun the other ranks wait
            return None
        n, device = self.args.num_samples, self.model_device
        cond = {"label": torch.arange(3, device=device).repeat_interleave(n),
                "radius": torch.full((3 * n, 1), self.args.radius, device=device)}
        rows = []
        for spec in cell.specs:  # the same starting noise for every weight
            g = torch.Generator(device=device).manual_seed(spec.seed)
            x = self.module.sample(cond=cond, spec=spec, generator=g)
            rows.append({"mean_radius": x.norm(dim=1).mean().item(), "nfe": self.module.last_nfe})
        return rows
'''

MY_YAML = '''\
# my.yaml: gf fit -c my.yaml
seed_everything: 0
trainer:
  default_root_dir: runs/mine
  max_steps: 2000
  accelerator: auto
  devices: 1
  logger: false
  enable_progress_bar: false
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${....default_root_dir}/checkpoints
        save_last: true
model:
  class_path: gf.module.GuidedFlowModule  # FM-OT; gf.diffusion.DiffusionModule for DDPM
  init_args:
    net:
      class_path: mypkg.net.MyNet
      init_args:
        num_labels: 3
        width: 64
    p_uncond: 0.2
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001
    sampling: {solver: midpoint, steps: 10}  # gf sample's default (a gf.sampling.SampleSpec's fields)
data:
  class_path: mypkg.data.MyDataModule
  init_args:
    num_train: 4096
    batch_size: 128
'''

#: what ``pip install`` of a package with ``[project.entry-points."gf.tasks"] mytask = "mypkg.tasks:MyTask"``
#: writes next to it; the test puts it on PYTHONPATH instead of installing
ENTRY_POINTS_TXT = "[gf.tasks]\nmytask = mypkg.tasks:MyTask\n"

PYPROJECT = '''\
[project]
name = "mypkg"
version = "0.1"
dependencies = ["gf"]

[project.entry-points."gf.tasks"]
mytask = "mypkg.tasks:MyTask"
'''


def write_package(where: Path, entry_point: bool = False) -> None:
    pkg = where / "mypkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "data.py").write_text(DATA_PY)
    (pkg / "net.py").write_text(NET_PY)
    (pkg / "tasks.py").write_text(TASKS_PY)
    (where / "my.yaml").write_text(MY_YAML)
    if entry_point:
        info = where / "mypkg-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mypkg\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(ENTRY_POINTS_TXT)


def gf(*args, cwd, env_path, check=True):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", "GF_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(env_path), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "gf.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=env, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"gf {' '.join(map(str, args))} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture
def mypkg_importable(tmp_path, monkeypatch):
    """``mypkg`` written to ``tmp_path`` and importable in this process (and forgotten afterwards)."""
    write_package(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in [m for m in sys.modules if m == "mypkg" or m.startswith("mypkg.")]:
        del sys.modules[name]


def test_example_batches_follow_the_contract(mypkg_importable):
    """In process: the batch is a dict with x and a dict cond, and the loss runs on it through the net."""
    from gf.module import GuidedFlowModule, unpack_batch
    from mypkg.data import MyDataModule
    from mypkg.net import MyNet

    dm = MyDataModule(num_train=64, batch_size=16)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    x, cond = unpack_batch(batch)
    assert x.shape == (16, 2) and cond["label"].shape == (16,) and cond["radius"].shape == (16, 1)
    module = GuidedFlowModule(MyNet())
    loss = module.loss(x, cond)
    assert torch.isfinite(loss) and loss.requires_grad
    with torch.no_grad():  # guided sampling evaluates the null field through cond=None
        out = module.sample(cond=cond, guidance=2.0, shape=(2,), steps=2)
    assert out.shape == (16, 2) and torch.isfinite(out).all()


@pytest.mark.slow
def test_own_datamodule_trains_through_the_cli_and_task_plugins_run(tmp_path):
    write_package(tmp_path, entry_point=True)
    gf("fit", "-c", "my.yaml", "--trainer.max_steps", 8, "--trainer.limit_val_batches", 1, cwd=tmp_path,
       env_path=tmp_path)
    last = tmp_path / "runs" / "mine" / "checkpoints" / "last.ckpt"
    ckpt = torch.load(last, weights_only=True)
    assert ckpt["global_step"] == 8
    hp = ckpt["hyper_parameters"]
    assert hp["net"]["class_path"] == "mypkg.net.MyNet" and hp["_class_path"] == "gf.module.GuidedFlowModule"
    assert ckpt["gf_data_shape"] == [2]

    # a task given as module:Class (no install needed)
    gf("evaluate", "--task", "mypkg.tasks:MyTask", "--ckpt", last.parent, "--num-samples", 20, "--out", "a",
       cwd=tmp_path, env_path=tmp_path)
    rows = json.loads((tmp_path / "a.json").read_text())
    assert [r["guidance"] for r in rows] == [1.0, 2.0] and all(r["nfe"] == 20 for r in rows)
    assert all(math.isfinite(r["mean_radius"]) for r in rows)

    # the same task through the gf.tasks entry point its (simulated) installation declares
    proc = gf("--help", cwd=tmp_path, env_path=tmp_path)
    assert "mytask" in proc.stdout
    gf("evaluate", "--task", "mytask", "--ckpt", last, "--guidance", "3", "--num-samples", 20, "--out", "b",
       cwd=tmp_path, env_path=tmp_path)
    assert [r["guidance"] for r in json.loads((tmp_path / "b.json").read_text())] == [3.0]

