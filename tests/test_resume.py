"""Fault tolerance: a run killed with SIGKILL and resumed from ``last.ckpt`` ends where an uninterrupted run ends;
a non-finite loss stops training with a one-line error naming the batch, or is skipped and counted."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from torch.utils.data import TensorDataset

from datamodules.loaders import RandomFlip, ResumableDataLoader, train_loader
from gf.module import GuidedFlowModule
from gf.nets import MLPVelocityNet
from gf.nonfinite import combine_rank_messages, nonfinite_message
from gf.step_rng import step_seed

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "toy2d.yaml"
BATCH, BATCHES_PER_EPOCH, CKPT_EVERY, STEPS = 32, 6, 4, 24
# epochs of 6 batches (5 samples dropped), a checkpoint every 4 steps (8: mid-epoch 1, 12: end of epoch 1),
# validation with the EMA swapped in every 5 steps, the EMA on every step (configs/toy2d.yaml)
TINY = ["--data.init_args.num_train", BATCH * BATCHES_PER_EPOCH + 5, "--data.init_args.batch_size", BATCH,
        "--data.init_args.num_val", 64, "--trainer.max_steps", STEPS, "--trainer.val_check_interval", 5,
        "--trainer.log_every_n_steps", 5, "--model.init_args.net.init_args.width", 32]

HELPERS = '''
import os
import signal

from lightning.pytorch.callbacks import Callback

from datamodules.toy2d import Toy2DMixtureDataModule


class KillAt(Callback):
    """SIGKILL this process when training step ``step`` has finished (no chance to clean up or save)."""

    def __init__(self, step: int = 10) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)


class NaNToy2D(Toy2DMixtureDataModule):
    """The toy mixture with one NaN coordinate in training sample 3 (so one batch per epoch has a NaN loss)."""

    path = "fixtures/nan-toy.pt"

    def setup(self, stage=None):
        super().setup(stage)
        self.train_set.tensors[0][3, 0] = float("nan")
'''


def gf(*args, cwd, helpers=None, check=True):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", "GF_NUM_THREADS": "1"}
    if helpers is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(helpers), str(ROOT), env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, "-m", "gf.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=env, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"gf {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def tiny_config(directory: Path, every_n_train_steps: int) -> Path:
    """configs/toy2d.yaml with a checkpoint every ``every_n_train_steps`` steps (the callback list is not
    addressable element-wise from the command line)."""
    text = CONFIG.read_text()
    assert text.count("every_n_train_steps: 1000") == 1
    path = directory / f"toy2d_ckpt{every_n_train_steps}.yaml"
    path.write_text(text.replace("every_n_train_steps: 1000", f"every_n_train_steps: {every_n_train_steps}"))
    return path


def fit(run: Path, *extra, cwd, helpers=None, check=True):
    return gf("fit", "-c", tiny_config(cwd, CKPT_EVERY), "--trainer.default_root_dir", run, *TINY, *extra, cwd=cwd,
              helpers=helpers, check=check)


def kill_at(step: int) -> str:
    return '--trainer.callbacks+={"class_path": "gf_test_helpers.KillAt", "init_args": {"step": %d}}' % step


def last(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)


def max_abs_diff(a, b) -> float:
    """Largest absolute difference over two nested structures of tensors / numbers (structure must match)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (sorted(a), sorted(b) if isinstance(b, dict) else b)
        return max([max_abs_diff(a[k], b[k]) for k in a] or [0.0])
    if isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b)
        return max([max_abs_diff(x, y) for x, y in zip(a, b)] or [0.0])
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.shape == b.shape, (a.shape, getattr(b, "shape", b))
        return float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    if isinstance(a, (int, float)):
        return abs(float(a) - float(b))
    assert a == b, (a, b)
    return 0.0


def weights(ckpt: dict) -> dict:
    """raw weights, EMA weights (and its n_averaged), optimizer state of a checkpoint written with EMA."""
    return {"raw": ckpt["current_model_state"], "ema": ckpt["state_dict"], "averaging": ckpt["averaging_state"],
            "optimizer": ckpt["optimizer_states"]}


def ema_callback_state(ckpt: dict) -> dict:
    (key,) = [k for k in ckpt["callbacks"] if k.startswith("EMAWeightAveraging")]
    return ckpt["callbacks"][key]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run, and one SIGKILLed twice: after step 10 (last checkpoint: step 8, mid-epoch 1), then,
    resumed, after step 14 (last checkpoint: step 12, the end of epoch 1), then resumed to the end."""
    root = tmp_path_factory.mktemp("resume")
    helpers = root / "helpers"
    helpers.mkdir()
    (helpers / "gf_test_helpers.py").write_text(textwrap.dedent(HELPERS))
    fit(root / "full", cwd=root)
    killed = root / "killed"
    first = fit(killed, kill_at(10), cwd=root, helpers=helpers, check=False)
    at_first = last(killed)
    second = fit(killed, kill_at(14), "--ckpt_path", "last", cwd=root, helpers=helpers, check=False)
    at_second = last(killed)
    fit(killed, "--ckpt_path", "last", cwd=root)
    return root, helpers, [(first, at_first), (second, at_second)]


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_weights(runs):
    root, helpers, kills = runs
    for (proc, _), step in zip(kills, (10, 14)):
        assert proc.returncode == -9, f"not killed at step {step}: {proc.returncode}\n{proc.stderr[-2000:]}"
    (_, mid), (_, end) = kills
    assert (mid["global_step"], mid["epoch"]) == (8, 1)  # mid-epoch: batch 2 of 6 comes next
    assert mid["loops"]["fit_loop"]["state_dict"]["combined_loader"], "the loader's position is not saved"
    assert (end["global_step"], end["epoch"]) == (12, 1)  # after the last batch of epoch 1

    full, resumed = last(root / "full"), last(root / "killed")
    assert full["global_step"] == resumed["global_step"] == STEPS
    diffs = {k: max_abs_diff(v, weights(resumed)[k]) for k, v in weights(full).items()}
    print(f"max |uninterrupted - killed twice and resumed| at step {STEPS}: {diffs}")
    assert all(d <= 1e-6 for d in diffs.values()), diffs
    assert ema_callback_state(full) == ema_callback_state(resumed) == {"latest_update_step": STEPS}
    assert full["averaging_state"]["n_averaged"].item() == STEPS
    assert full["epoch"] == resumed["epoch"] == 3


@pytest.mark.slow
def test_the_comparison_can_fail(runs):
    """Controls: another seed differs; so does a resume whose checkpoint lost the loader position (the data order
    restarts at the beginning of the epoch) -- the position in the checkpoint is what keeps resume exact."""
    root, helpers, _ = runs
    fit(root / "seed1", "--seed_everything", 1, cwd=root)
    assert max_abs_diff(weights(last(root / "full"))["raw"], weights(last(root / "seed1"))["raw"]) > 1e-3

    run = root / "no_loader_state"
    (run / "checkpoints").mkdir(parents=True)
    ckpt = torch.load(root / "killed" / "checkpoints" / "epoch=1-step=8.ckpt", map_location="cpu",
                      weights_only=True)
    del ckpt["loops"]["fit_loop"]["state_dict"]["combined_loader"]
    torch.save(ckpt, run / "checkpoints" / "last.ckpt")
    fit(run, "--ckpt_path", "last", cwd=root)
    (final,) = (run / "checkpoints").glob(f"*-step={STEPS}.ckpt")  # (last.ckpt is taken: Lightning writes last-v1)
    final = torch.load(final, map_location="cpu", weights_only=True)
    assert final["global_step"] == STEPS
    diff = max_abs_diff(weights(last(root / "full"))["raw"], weights(final)["raw"])
    assert diff > 1e-4, diff


# ---------------------------------------------------------------------------------------------- in-process parts

def test_step_seeds_are_distinct_and_stable():
    seeds = {step_seed(0, s, b, r) for s in range(50) for b in range(3) for r in range(4)}
    assert len(seeds) == 50 * 3 * 4 and all(0 <= x < 2**63 for x in seeds)
    assert step_seed(0, 7, 1, 2) == step_seed(0, 7, 1, 2) != step_seed(1, 7, 1, 2)


def flips_data(n: int = 40) -> RandomFlip:
    """``(x, i)`` items whose ``x`` (a ramp) shows whether it was flipped."""
    return RandomFlip(TensorDataset(torch.arange(n * 4, dtype=torch.float32).reshape(n, 1, 1, 4), torch.arange(n)))


def take(loader, k: int) -> list:
    return [b for _, b in zip(range(k), loader)]


def same(a: list, b: list) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for p, q in zip(a, b) for x, y in zip(p, q))


@pytest.mark.parametrize("num_workers", [0, 2])
def test_loader_position_and_flips_resume(num_workers):
    """A loader restored mid-epoch yields the same next batches, flips included (in workers too, persistent ones
    across epochs): order and flips are a function of (seed, epoch), not of what ran before."""
    kw = dict(batch_size=4, seed=3, num_workers=num_workers, persistent_workers=num_workers > 0)
    loader = train_loader(flips_data(), **kw)
    loader.sampler.set_epoch(2)
    it = iter(loader)
    for _ in range(3):
        next(it)
    state = loader.state_dict()
    want = [next(it) for _ in range(4)]
    assert any(not torch.equal(x[0, 0, 0], torch.sort(x[0, 0, 0]).values) for x, _ in want)  # some flipped

    again = train_loader(flips_data(), **kw)  # a new process: epoch 0 until the state says otherwise
    again.load_state_dict(state)
    assert same(want, take(again, 4))

    fresh = train_loader(flips_data(), **kw)
    fresh.sampler.set_epoch(2)
    first = take(fresh, 7)
    assert same(first[3:], want)  # the order (and the flips) are a function of the seed and the epoch
    fresh.sampler.set_epoch(3)  # a new epoch: (persistent) workers see it and flip afresh
    later = take(fresh, 4)
    assert not same(later, first[:4])
    reference = flips_data()
    reference.aug_seed = 3
    reference.set_aug_epoch(3)
    for x, idx in later:
        assert all(torch.equal(x[j], reference[int(i)][0]) for j, i in enumerate(idx))


def test_loader_resumes_a_distributed_sampler_at_its_epoch():
    """Under DDP Lightning swaps in a DistributedSampler and sets its epoch only after it made the resumed
    iterator; the loader's state carries the epoch, so the resumed order is that epoch's."""
    from torch.utils.data.distributed import DistributedSampler

    def make():
        data = flips_data()
        sampler = DistributedSampler(data, num_replicas=2, rank=1, shuffle=True, seed=5)
        return ResumableDataLoader(data, batch_size=4, sampler=sampler, drop_last=True)

    loader = make()
    loader.sampler.set_epoch(3)
    it = iter(loader)
    next(it)
    state = loader.state_dict()
    want = [next(it) for _ in range(3)]
    again = make()
    again.load_state_dict(state)
    assert same(want, take(again, 3))


def test_loader_saved_after_an_epoch_begins_the_next():
    """A state saved after an epoch's last batch restores to the next epoch's start (Lightning begins that epoch;
    restoring the spent iterator would give it no batches)."""
    loader = train_loader(flips_data(10), batch_size=4, seed=0)  # 2 batches, 2 samples dropped
    spent = take(loader, 2)
    state = loader.state_dict()
    assert state["gf_sampler_epoch"] == 0 and state["gf_batches_yielded"] == 2
    again = train_loader(flips_data(10), batch_size=4, seed=0)
    again.load_state_dict(state)
    assert again.sampler.epoch == 1
    got = take(again, 5)
    assert len(got) == 2 and not same(got, spent)
    reference = train_loader(flips_data(10), batch_size=4, seed=0)
    reference.sampler.set_epoch(1)
    assert same(got, take(reference, 2))


def test_map_style_training_loaders_are_resumable():
    from datamodules.images import DigitsDataModule, RandomImageDataModule
    from datamodules.toy2d import Toy2DMixtureDataModule

    for dm in (Toy2DMixtureDataModule(num_train=64, num_val=8, batch_size=8), DigitsDataModule(),
               RandomImageDataModule(image_size=8, num_images=12, batch_size=2)):
        dm.setup("fit")
        loader = dm.train_dataloader()
        assert isinstance(loader, ResumableDataLoader) and loader.sampler.seed == dm.seed, type(dm).__name__
        assert hasattr(loader, "state_dict") and hasattr(loader, "load_state_dict")  # what Lightning saves


def test_nonfinite_option_is_checked_and_passed_on():
    net = MLPVelocityNet(dim=2, num_classes=3)
    with pytest.raises(ValueError, match=r"nonfinite must be 'error' .* or 'skip' .*got 'ignore'"):
        GuidedFlowModule(net, nonfinite="ignore")
    from gf.diffusion import DiffusionModule
    from tasks.rl.module import DiffusionPlanner, FlowPlanner
    from tasks.tts.module import TTSFlowModule

    for cls in (DiffusionModule, FlowPlanner, DiffusionPlanner, TTSFlowModule):
        import inspect

        assert inspect.signature(cls.__init__).parameters["nonfinite"].default == "error", cls
    assert DiffusionModule(net, nonfinite="skip").nonfinite == "skip"
    assert FlowPlanner(MLPVelocityNet(dim=2, num_classes=3), obs_dim=2, act_dim=1, idm_hidden=8,
                       nonfinite="skip").nonfinite == "skip"


def test_skip_drops_the_whole_accumulated_step():
    """nonfinite="skip" with gradient accumulation: a NaN micro-batch drops its optimizer step (the other
    micro-batch's gradients too), later steps train on."""
    from lightning.pytorch import Trainer
    from torch.utils.data import DataLoader

    torch.manual_seed(0)
    x, y = torch.randn(16, 2), torch.randint(0, 3, (16,))
    x[5, 1] = float("nan")  # batch 1 (of 4 batches of 4): the second micro-batch of optimizer step 1
    module = GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1), nonfinite="skip")
    trainer = Trainer(max_steps=2, accumulate_grad_batches=2, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, accelerator="cpu", devices=1)
    trainer.fit(module, DataLoader(TensorDataset(x, y), batch_size=4))
    assert trainer.global_step == 2 and module.nonfinite_skipped == 1
    adam = trainer.optimizers[0]
    assert {int(state["step"]) for state in adam.state.values()} == {1}  # one real update, not two
    assert all(torch.isfinite(p).all() for p in module.parameters())


def test_nonfinite_message_names_the_batch():
    class DM:
        manifest = "data/tts/manifest.jsonl"

    msg = nonfinite_message(float("nan"), step=12, epoch=1, batch_idx=5, rank=0, datamodule=DM(),
                            batch={"x": torch.zeros(5), "id": ["a", "b", "c", "d", "e"]})
    assert msg == ("non-finite training loss (nan) at global step 12 (epoch 1, batch 5, rank 0) of DM "
                   "(manifest=data/tts/manifest.jsonl); samples: id=['a', 'b', 'c'] (+2 more); "
                   "set model.init_args.nonfinite: skip to skip such batches")
    assert combine_rank_messages([None, "m1", None, "m3"]) == "m1 (and on 1 more rank)"
    assert combine_rank_messages([None, None]) is None


# ---------------------------------------------------------------------------------------------- non-finite e2e

NAN_ARGS = ["--data", "gf_test_helpers.NaNToy2D", "--data.init_args.num_train", BATCH * BATCHES_PER_EPOCH,
            "--data.init_args.batch_size", BATCH, "--data.init_args.num_val", 64, "--trainer.max_steps",
            BATCHES_PER_EPOCH, "--trainer.val_check_interval", BATCHES_PER_EPOCH,
            "--model.init_args.net.init_args.width", 32]


@pytest.fixture(scope="module")
def helpers_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("helpers")
    (d / "gf_test_helpers.py").write_text(textwrap.dedent(HELPERS))
    return d


@pytest.mark.slow
def test_nonfinite_loss_stops_with_one_line(tmp_path, helpers_dir):
    proc = gf("fit", "-c", tiny_config(tmp_path, BATCHES_PER_EPOCH), "--trainer.default_root_dir", tmp_path / "run", *NAN_ARGS,
              cwd=tmp_path, helpers=helpers_dir, check=False)
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    line = lines[-1]
    assert line.startswith("gf fit: non-finite training loss (nan) at global step "), line
    assert "(epoch 0, batch " in line and "NaNToy2D (path=fixtures/nan-toy.pt)" in line, line
    assert "nonfinite: skip" in line


@pytest.mark.slow
def test_nonfinite_loss_skipped_and_counted(tmp_path, helpers_dir):
    run = tmp_path / "run"
    gf("fit", "-c", tiny_config(tmp_path, BATCHES_PER_EPOCH), "--trainer.default_root_dir", run, *NAN_ARGS,
       "--model.init_args.nonfinite", "skip", cwd=tmp_path, helpers=helpers_dir)
    ckpt = last(run)
    assert ckpt["global_step"] == BATCHES_PER_EPOCH
    assert ckpt["gf_train_state"]["nonfinite_skipped"] == 1  # one NaN sample -> one batch of the epoch
    for state in (ckpt["state_dict"], ckpt["current_model_state"]):
        assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
