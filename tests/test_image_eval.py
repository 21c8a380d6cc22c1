"""The image evaluation plugin: Frechet distances, reference caching, class agreement, `gf evaluate`."""

import json

import numpy as np
import pytest
import scipy.linalg
import torch
from torch import nn

from datamodules.images import DigitsDataModule
from tasks.image.classifier import load_classifier, save_classifier, train_classifier
from tasks.image.metrics import InceptionFeatures, class_agreement, feature_stats, frechet_distance, reference_stats
from tests.test_cli import ROOT, gf


class StandIn(nn.Module):
    """A small fixed feature map standing in for Inception in fast tests."""

    num_features = 6
    name = "standin"

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.register_buffer("w", torch.randn(64, 6, generator=g))

    def forward(self, x):
        return torch.tanh(x.flatten(1)[:, :64].float() @ self.w)


def closed_form_fd(a, b):
    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = scipy.linalg.sqrtm(s1 @ s2).real
    return float(((mu1 - mu2) ** 2).sum() + np.trace(s1 + s2 - 2 * covmean))


@pytest.fixture(scope="module")
def digits():
    dm = DigitsDataModule()
    dm.setup()
    return dm


def test_frechet_distance_matches_closed_form(digits):
    ext = StandIn()
    real, fake = digits.train_x[:600], (digits.train_x[600:1200] * 0.7 + 0.1)
    mu, sigma = feature_stats(ext, real)
    fd = frechet_distance(ext, (mu, sigma, real.shape[0]), fake)
    ref = closed_form_fd(ext(real).double().numpy(), ext(fake).double().numpy())
    assert fd == pytest.approx(ref, rel=1e-3, abs=1e-6)
    same = frechet_distance(ext, (mu, sigma, real.shape[0]), digits.train_x[600:1200])
    assert same < fd / 5  # same distribution scores far lower than a shifted one


def test_reference_stats_are_streamed_and_cached(digits, tmp_path):
    ext = StandIn()
    mu, sigma, n = reference_stats(ext, digits, "train", 300, tmp_path, batch_size=64, progress=False)
    (path,) = tmp_path.glob("*.npz")
    assert n == 300 and path.name.startswith("sklearn_digits8-train-") and path.name.endswith("_standin_n300.npz")
    ref_mu, ref_sigma = feature_stats(ext, digits.train_x[:300])  # one pass over the images held in memory
    assert np.allclose(mu, ref_mu) and np.allclose(sigma, ref_sigma)

    class Exploding(StandIn):
        def forward(self, x):
            raise AssertionError("the cache must be used")

    mu2, sigma2, _ = reference_stats(Exploding(), digits, "train", 300, tmp_path, progress=False)
    assert np.array_equal(mu, mu2) and np.array_equal(sigma, sigma2)
    reference_stats(ext, digits, "val", 100, tmp_path, progress=False)
    reference_stats(ext, digits, "train", 200, tmp_path, progress=False)
    assert len(list(tmp_path.glob("*.npz"))) == 3  # another split or count gets its own entry


def test_reference_statistics_files_in_published_formats(digits, tmp_path):
    from tasks.image.metrics import read_stats_file

    ext = StandIn()
    mu, sigma = feature_stats(ext, digits.train_x[:200])
    np.savez(tmp_path / "pytorch_fid.npz", mu=mu, sigma=sigma)  # pytorch-fid --save-stats, ADM's reference batches
    got_mu, got_sigma, n = read_stats_file(tmp_path / "pytorch_fid.npz", ext)
    assert np.array_equal(got_mu, mu) and np.array_equal(got_sigma, sigma) and n == 0
    images = np.round((digits.train_x[:200].permute(0, 2, 3, 1).numpy() + 1) * 127.5).astype(np.uint8)
    np.savez(tmp_path / "adm_batch.npz", arr_0=images)  # ADM's image batches: uint8 N x H x W x C
    img_mu, _, n = read_stats_file(tmp_path / "adm_batch.npz", ext, progress=False)
    assert n == 200 and np.allclose(img_mu, mu, atol=0.02)  # the same images, quantised to uint8
    np.savez(tmp_path / "bad.npz", features=mu)
    with pytest.raises(KeyError, match="'mu' and 'sigma'"):
        read_stats_file(tmp_path / "bad.npz", ext)
    with pytest.raises(ValueError, match="6-d statistics, but standin has 8 features"):
        read_stats_file(tmp_path / "pytorch_fid.npz", type("Wide", (StandIn,), {"num_features": 8})())


def test_classifier_and_class_agreement(digits, tmp_path):
    model, acc = train_classifier(digits.train_x, digits.train_y, digits.val_x, digits.val_y, 10, epochs=10,
                                  log=lambda *_: None)
    assert acc > 0.8
    path = save_classifier(model, tmp_path / "clf.pt", dataset="digits")
    loaded, meta = load_classifier(path)
    assert meta["dataset"] == "digits" and loaded.feature_dim == 128
    agree, per_class = class_agreement(path, digits.val_x, digits.val_y)
    assert agree == pytest.approx(acc, abs=1e-6) and len(per_class) == 10
    wrong, _ = class_agreement(path, digits.val_x, (digits.val_y + 1) % 10)
    assert wrong < 0.3
    with pytest.raises(FileNotFoundError, match="train_classifier"):
        load_classifier(tmp_path / "none.pt")


@pytest.mark.slow
def test_inception_extractor_runs():
    ext = InceptionFeatures()
    x = torch.rand(3, 1, 32, 32) * 2 - 1
    f = ext(x)
    assert f.shape == (3, 2048) and torch.isfinite(f).all() and f.abs().sum() > 0
    # the extractor feeds the model a channels-last batch (faster on CPU): the same features as NCHW
    u = torch.nn.functional.interpolate(torch.round((x.repeat(1, 3, 1, 1) + 1) * 127.5), size=(299, 299),
                                        mode="bilinear", align_corners=False)
    with torch.no_grad():
        ref = ext.model(((u - 128.0) / 128.0).contiguous()).flatten(1)
    assert torch.allclose(f, ref, rtol=1e-4, atol=1e-4)


TINY_CONFIG = """
seed_everything: 0
trainer:
  default_root_dir: {root}
  max_steps: 30
  accelerator: cpu
  devices: 1
  enable_progress_bar: false
  limit_val_batches: 1
  callbacks:
    - class_path: lightning.pytorch.callbacks.EMAWeightAveraging
      init_args:
        decay: 0.9
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: {root}/checkpoints
        save_last: true
    - class_path: tasks.image.callbacks.SampleGridCallback
      init_args:
        guidance: [1.0, 2.0]
        every_n_steps: 0
        sampling: {{steps: 2}}
    - class_path: tasks.image.callbacks.FIDCallback
      init_args:
        every_n_steps: 0
        at_end: true
        classifier: {clf}
        num_samples: 20
        ref_num: 100
        sampling: {{steps: 2}}
model:
  class_path: {model}
  init_args:
    net:
      class_path: gf.nets.ADMUNet
      init_args: {{image_size: 8, in_channels: 1, model_channels: 16, num_res_blocks: 1, channel_mult: [1, 2],
                  attention_resolutions: [4], num_head_channels: 16, dropout: 0.0, num_classes: 10}}
    optimizer:
      class_path: torch.optim.Adam
      init_args: {{lr: 0.001}}
    data_shape: [1, 8, 8]
data:
  class_path: datamodules.images.DigitsDataModule
  init_args: {{batch_size: 32}}
"""


def test_evaluate_image_end_to_end(tmp_path, digits):
    model, _ = train_classifier(digits.train_x, digits.train_y, digits.val_x, digits.val_y, 10, epochs=2,
                                log=lambda *_: None)
    clf = save_classifier(model, tmp_path / "clf.pt", dataset="digits")
    ckpts = []
    for name, cls in [("fm", "gf.module.GuidedFlowModule"), ("dd", "gf.diffusion.DiffusionModule")]:
        cfg = tmp_path / f"{name}.yaml"
        cfg.write_text(TINY_CONFIG.format(root=tmp_path / name, model=cls, clf=clf))
        gf("fit", "-c", cfg, cwd=tmp_path)
        assert (tmp_path / name / "samples" / "final.png").is_file()  # the grid written when fit ends
        assert list((tmp_path / name / "fid_refs").glob("*.npz"))  # the in-fit domain FD ran
        ckpts.append(str(tmp_path / name / "checkpoints"))
    out = tmp_path / "eval"
    ckpts[1] += "@midpoint+ddim"  # the diffusion checkpoint gets its own solvers
    gf("evaluate", "--task", "image", "--ckpt", ",".join(ckpts), "--guidance", "1,2", "--nfe", "2,4",
       "--solver", "midpoint", "--num-samples", 20, "--metrics", "fd,agreement", "--classifier", clf,
       "--ref-num", 100, "--ref-cache", tmp_path / "refs", "--out", out, cwd=tmp_path)
    rows = json.loads(out.with_name("eval.json").read_text())
    cells = sorted((r["method"], r["solver"], r["nfe"], r["guidance"]) for r in rows)
    assert cells == sorted([(m, s, n, w) for m, s in [("FM-OT", "midpoint"), ("DDPM", "midpoint"), ("DDPM", "ddim")]
                            for n in (2, 4) for w in (1.0, 2.0)])
    for r in rows:
        assert r["fd"] >= 0 and 0 <= r["agreement"] <= 1 and r["num_samples"] == 20
        assert r["fd_extractor"] == "classifier:clf.pt" and r["reference"].startswith("sklearn_digits8-train-")
        assert r["reference"].endswith("[:100]") and r["weights_sha256"] and r["class"].endswith("Module")
        assert r["steps"] == (r["nfe"] // 2 if r["solver"] == "midpoint" else r["nfe"])
    assert (tmp_path / "eval_fd_vs_w.png").is_file() and (tmp_path / "eval_pareto.png").is_file()
    assert list((tmp_path / "refs").glob("sklearn_digits8-train-*_classifier-clf.pt_n100.npz"))
    # --resume keeps computed cells and adds only the missing ones (here: guidance 3)
    args = ("evaluate", "--task", "image", "--ckpt", ckpts[0], "--guidance", "1,2,3", "--nfe", "2,4", "--solver",
            "midpoint", "--num-samples", 20, "--metrics", "fd,agreement", "--classifier", clf, "--ref-num", 100,
            "--ref-cache", tmp_path / "refs", "--out", out, "--resume")
    gf(*args, cwd=tmp_path)
    again = json.loads(out.with_name("eval.json").read_text())
    assert len(again) == len(rows) + 2
    old = {r["cell_key"]: r["fd"] for r in rows}
    assert all(old[r["cell_key"]] == r["fd"] for r in again if r["cell_key"] in old)
    assert {r["step"] for r in again} == {30}  # the checkpoint's global_step (max_steps of TINY_CONFIG)
    # weights retrained at the same path and step are new weights: --resume recomputes their rows
    last = tmp_path / "fm" / "checkpoints" / "last.ckpt"
    state = torch.load(last, weights_only=False)
    name = next(k for k in state["state_dict"] if k.endswith("weight"))
    state["state_dict"][name] = state["state_dict"][name] + 0.05
    torch.save(state, last)
    gf(*args, cwd=tmp_path)
    fresh = json.loads(out.with_name("eval.json").read_text())
    fm_rows = [r for r in fresh if r["method"] == "FM-OT"]
    assert len(fm_rows) == 2 * 6 and len({r["weights_sha256"] for r in fm_rows}) == 2  # both weights' rows kept
    before = {(r["solver"], r["steps"], r["guidance"]): r["fd"] for r in again if r["method"] == "FM-OT"}
    old_sha = next(r["weights_sha256"] for r in rows if r["method"] == "FM-OT")
    new = [r for r in fm_rows if r["weights_sha256"] != old_sha]
    assert len(new) == 6 and all(r["fd"] != before[(r["solver"], r["steps"], r["guidance"])] for r in new)
    table = out.with_name("eval.json")
    # --ddim-eps picks the DDIM convention of a diffusion checkpoint, and a cell of the other convention is new
    dd = ckpts[1].split("@")[0]
    for conv in ("from_x1", "raw", "from_x1"):
        gf("evaluate", "--task", "image", "--ckpt", dd, "--guidance", "2", "--nfe", "2", "--solver", "ddim",
           "--ddim-eps", conv, "--num-samples", 20, "--metrics", "agreement", "--classifier", clf, "--ref-num", 100,
           "--ref-cache", tmp_path / "refs", "--out", out, "--resume", cwd=tmp_path)
    # ... and --clip-x1 sets the clipping of x1_hat (TINY_CONFIG's DDPM has none): 1 is a new cell, none is not
    for clip in ("1", "none"):
        gf("evaluate", "--task", "image", "--ckpt", dd, "--guidance", "2", "--nfe", "2", "--solver", "ddim",
           "--ddim-eps", "raw", "--clip-x1", clip, "--num-samples", 20, "--metrics", "agreement", "--classifier", clf, "--ref-num", 100,
           "--ref-cache", tmp_path / "refs", "--out", out, "--resume", cwd=tmp_path)
    ddim = [r for r in json.loads(table.read_text()) if r["solver"] == "ddim" and r["guidance"] == 2.0 and r["nfe"] == 2]
    # the first run's (from_x1, unclipped) cell was reused, not computed again
    assert sorted((r["ddim_eps"], r["clip_x1"] or 0) for r in ddim) == [("from_x1", 0), ("raw", 0), ("raw", 1.0)]
    proc = gf("evaluate", "--task", "image", "--ckpt", dd, "--steps", "2", "--clip-x1", "0", cwd=tmp_path,
              check=False)
    assert proc.returncode != 0 and "--clip-x1" in proc.stderr and "'none'" in proc.stderr
    proc = gf("evaluate", "--task", "image", "--ckpt", ",", "--steps", "2", cwd=tmp_path, check=False)
    assert proc.returncode != 0 and "names no checkpoint" in proc.stderr


def test_evaluate_rejects_bad_metric(tmp_path):
    proc = gf("evaluate", "--task", "image", "--ckpt", "x", "--steps", "2", "--metrics", "fid,is", cwd=tmp_path,
              check=False)
    assert proc.returncode != 0 and "'is'" in proc.stderr


def test_imagenet_configs_print(tmp_path):
    for name in ("imagenet64_fmot", "imagenet64_fmcs", "imagenet64_ddpm"):
        proc = gf("fit", "-c", ROOT / "configs" / f"{name}.yaml", "--print_config", cwd=tmp_path)
        assert "model_channels: 196" in proc.stdout and "p_uncond: 0.2" in proc.stdout and "lr: 0.0001" in proc.stdout


def test_imagenet_fmcs_config_is_the_fmot_config_with_the_cosine_scheduler():
    """FM-CS differs from FM-OT only in its scheduler (and names): the real-shape training of FM-OT covers its net,
    optimizer and trainer."""
    import yaml

    fmot, fmcs = (yaml.safe_load((ROOT / "configs" / f"imagenet64_{m}.yaml").read_text()) for m in ("fmot", "fmcs"))
    assert fmcs["model"]["init_args"].pop("scheduler") == "gf.paths.CosineScheduler"
    assert fmot["model"]["init_args"].pop("scheduler") is None
    assert fmcs["trainer"].pop("default_root_dir") == "runs/imagenet64_fmcs"
    fmot["trainer"].pop("default_root_dir")
    assert fmcs == fmot


@pytest.mark.slow
@pytest.mark.parametrize("name", ["imagenet64_fmot", "imagenet64_ddpm"])
def test_imagenet_config_trains_two_steps_on_real_shape(tmp_path, name):
    """The full-size network and optimizer of the ImageNet-64 flow and diffusion configs (FM-CS: the flow's with
    another scheduler, above), on random tensors of the real shape."""
    gf("fit", "-c", ROOT / "configs" / f"{name}.yaml", "--data", "datamodules.images.RandomImageDataModule",
       "--data.init_args.image_size", 64, "--data.init_args.num_images", 8, "--data.init_args.batch_size", 2,
       "--trainer.max_steps", 2, "--trainer.accelerator", "cpu", "--trainer.devices", 1, "--trainer.strategy", "auto",
       "--trainer.precision", "32-true", "--trainer.limit_val_batches", 0, "--trainer.logger", "false",
       "--trainer.callbacks", '[{"class_path": "lightning.pytorch.callbacks.EMAWeightAveraging"}]',
       "--trainer.default_root_dir", tmp_path / "run", cwd=tmp_path)


def _rank_generate(rank, world, port, out):
    import torch.distributed as dist

    from gf.distributed import current
    from gf.module import GuidedFlowModule
    from gf.evaluation.sweep import sample_sweep
    from tests.test_unet import tiny

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    torch.manual_seed(0)
    module = GuidedFlowModule(tiny(), data_shape=[1, 16, 16]).eval()
    labels = torch.arange(10) % 10
    res = sample_sweep(module, [1.0, 2.0], labels, steps=2, solver="euler", seed=0, batch_size=4, dist=current())
    if rank == 0:
        torch.save({"samples": res.samples, "cond": res.cond, "nfe": res.nfe}, out)
    dist.destroy_process_group()


def test_sweep_splits_across_ranks_and_gathers(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "gathered.pt"
    mp.spawn(_rank_generate, args=(2, port, str(out)), nprocs=2, join=True)
    got = torch.load(out)
    assert got["samples"].shape == (2, 10, 1, 16, 16) and got["nfe"] == [2, 2]
    assert torch.equal(got["cond"], torch.arange(10))
    assert torch.isfinite(got["samples"]).all()  # every slot (initialised to NaN) was filled by some rank


def test_plots_use_each_cells_lowest_seed(tmp_path):
    from tasks.image.evaluate import lowest_seed, plot_sweep

    def row(w, seed, fid, ckpt="a.ckpt"):
        return {"method": "FM-OT", "solver": "midpoint", "steps": 10, "nfe": 20, "guidance": w, "seed": seed,
                "checkpoint": ckpt, "precision": "bf16", "fid": fid}

    rows = [row(1.0, 0, 5.0), row(1.0, 1, 4.0), row(1.0, 2, 6.0), row(1.5, 0, 3.0), row(1.0, 1, 7.0, "b.ckpt")]
    kept = lowest_seed(rows)
    # seeds 1 and 2 of (a, w = 1) are the spread of seed 0's cell; b's only row (seed 1) is its cell's lowest
    assert [(r["checkpoint"], r["guidance"], r["seed"]) for r in kept] == [("a.ckpt", 1.0, 0), ("a.ckpt", 1.5, 0),
                                                                           ("b.ckpt", 1.0, 1)]
    assert all(p.stat().st_size > 0 for p in plot_sweep(rows, tmp_path / "sweep", "fid"))


def test_sweep_plot_separates_ddim_conventions(tmp_path):
    from tasks.image.evaluate import lowest_seed, plot_sweep, series, series_label

    def row(w, eps, fid, solver="ddim"):
        return {"method": "DDPM", "solver": solver, "steps": 20, "nfe": 20, "guidance": w, "seed": 0,
                "num_samples": 500, "checkpoint": "a.ckpt", "step": 6000, "precision": "bf16", "fid": fid,
                "ddim_eps": eps, "clip_x1": 1.0}

    rows = [row(1.0, "raw", 10.0), row(2.0, "raw", 100.0), row(1.0, "from_x1", 10.0), row(2.0, "from_x1", 17.0),
            row(1.0, "from_x1", 12.0, solver="ddpm"), dict(row(2.0, "raw", 19.0), clip_x1=None),
            dict(row(2.0, "from_x1", 30.0), step=2000)]
    assert {series_label(series(r)) for r in rows} == {
        "DDPM (ddim, clip 1.0, raw) step 6000", "DDPM (ddim, clip 1.0, from_x1) step 6000",
        "DDPM (ddpm, clip 1.0) step 6000", "DDPM (ddim, raw) step 6000",  # no clipping: not named
        "DDPM (ddim, clip 1.0, from_x1) step 2000"}
    # a time grid is its own series too (two grids never share a curve)
    grid = dict(row(1.0, "raw", 10.0), time_grid="snr-cosine:200")
    assert series(grid) != series(row(1.0, "raw", 10.0)) and "grid snr-cosine:200" in series_label(series(grid))
    # precision is part of a series; a label names it where the series plotted together differ in it
    fp32 = dict(row(1.0, "raw", 10.0), precision="32")
    assert series(fp32) != series(row(1.0, "raw", 10.0)) and "precision" not in series_label(series(fp32))
    keys = [series(fp32), series(row(1.0, "raw", 10.0))]
    assert series_label(keys[0], keys) == "DDPM (ddim, clip 1.0, raw, precision 32) step 6000"
    # each convention, clipping and step is its own cell: none is dropped as another one's extra seed
    assert len(lowest_seed(rows)) == len(rows)
    assert all(p.stat().st_size > 0 for p in plot_sweep(rows, tmp_path / "sweep", "fid"))
