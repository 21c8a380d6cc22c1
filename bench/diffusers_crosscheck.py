"""Cross-check the DDPM baseline against diffusers' schedulers around the same ADM U-Net.

Trains the network of ``configs/mnist_ddpm.yaml`` (same data, batch, optimizer, EMA, p_uncond) in a plain
PyTorch loop with diffusers' ``DDPMScheduler`` (1,000 discrete steps, linear betas 1e-4..0.02, epsilon
prediction; ``add_noise`` for x_t) and samples it with ``DDIMScheduler`` (20 steps, the same CFG
``eps_u + w (eps_c - eps_u)``: diffusers' ``guidance_scale`` is the paper's ``w``). Then scores it, and
optionally a ``gf`` DiffusionModule checkpoint trained for the same number of steps (``--gf-ckpt``), with
the same domain FD / class agreement code, sample count and reference as ``gf evaluate --task image``.

diffusers is a bench extra (``pip install -e .[bench]``), never a runtime dependency of ``gf``.
The network is called with flow time ``t = 1 - k / 1000`` for diffusers' timestep ``k`` (``k = 0``: data).

    python bench/diffusers_crosscheck.py --steps 1000 --gf-ckpt runs/mnist_ddpm/checkpoints/step=1000.ckpt
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
import yaml
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datamodules.images import MNISTDataModule  # noqa: E402
from gf.nets import ADMUNet  # noqa: E402
from gf.evaluation.table import format_table, write_table  # noqa: E402
from gf.evaluation.sweep import load_module, sample_sweep  # noqa: E402
from tasks.image.metrics import ClassifierFeatures, class_agreement, frechet_distance, reference_stats  # noqa: E402


def config_values(path: Path) -> dict:
    cfg = yaml.safe_load(path.read_text())
    init = cfg["model"]["init_args"]
    ema = next(c["init_args"] for c in cfg["trainer"]["callbacks"] if c["class_path"].endswith("EMAWeightAveraging"))
    return {
        "net": init["net"]["init_args"],
        "lr": init["optimizer"]["init_args"]["lr"],
        "p_uncond": init["p_uncond"],
        "batch_size": cfg["data"]["init_args"]["batch_size"],
        "ema_decay": ema["decay"],
        # the optimizer step (1-based) whose weights start the EMA: Lightning's update_starting_at_step is 0-based
        "ema_start": 0 if ema.get("update_starting_at_step") is None else ema["update_starting_at_step"] + 1,
        "seed": cfg.get("seed_everything", 0),
    }


def train(cfg: dict, steps: int, log_every: int = 100):
    from diffusers import DDPMScheduler

    torch.manual_seed(cfg["seed"])
    dm = MNISTDataModule(batch_size=cfg["batch_size"], seed=0)
    dm.setup()
    net = ADMUNet(**cfg["net"])
    opt = torch.optim.Adam(net.parameters(), lr=cfg["lr"])
    sched = DDPMScheduler(num_train_timesteps=1000, beta_schedule="linear", prediction_type="epsilon")
    ema = None
    step, t0 = 0, time.time()
    while step < steps:
        for x1, y in dm.train_dataloader():
            k = torch.randint(0, 1000, (x1.shape[0],))
            noise = torch.randn_like(x1)
            xt = sched.add_noise(x1, noise, k)
            null = torch.rand(x1.shape[0]) < cfg["p_uncond"]  # per-sample condition dropout
            loss = torch.mean((net(1.0 - k.float() / 1000, xt, y, null_mask=null) - noise) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            if step == cfg["ema_start"] or (ema is None and cfg["ema_start"] == 0):
                ema = AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(cfg["ema_decay"]), use_buffers=True)
            elif ema is not None and step > cfg["ema_start"]:
                ema.update_parameters(net)
            if step % log_every == 0:
                print(f"step {step}  loss {loss.item():.4f}  {step / (time.time() - t0):.2f} it/s", flush=True)
            if step >= steps:
                break
    return (ema.module if ema is not None else net).eval(), dm


@torch.no_grad()
def sample_ddim(net, labels: torch.Tensor, w: float, num_steps: int, seed: int, batch_size: int = 250):
    from diffusers import DDIMScheduler

    sched = DDIMScheduler(num_train_timesteps=1000, beta_schedule="linear", prediction_type="epsilon",
                          clip_sample=True, set_alpha_to_one=False)
    sched.set_timesteps(num_steps)
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(0, labels.shape[0], batch_size):
        y = labels[i : i + batch_size]
        x = torch.randn((y.shape[0], *net_shape(net)), generator=g)
        for k in sched.timesteps:
            t = torch.full((y.shape[0],), 1.0 - float(k) / 1000)
            if w == 1.0:
                eps = net(t, x, y)
            else:
                both = net(torch.cat([t, t]), torch.cat([x, x]), torch.cat([y, y]),
                           null_mask=torch.arange(2 * y.shape[0]) >= y.shape[0])
                eps_c, eps_u = both.chunk(2)
                eps = eps_u + w * (eps_c - eps_u)
            x = sched.step(eps, k, x).prev_sample
        out.append(x)
    return torch.cat(out)


def net_shape(net) -> tuple[int, int, int]:
    return (net.in_channels, net.image_size, net.image_size)


def score(samples, labels, ext, ref, classifier) -> dict:
    return {"fd": frechet_distance(ext, ref, samples), "agreement": class_agreement(classifier, samples, labels)[0]}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "configs/mnist_ddpm.yaml"))
    p.add_argument("--steps", type=int, default=1000, help="training steps (compare with a gf checkpoint of as many)")
    p.add_argument("--gf-ckpt", default=None, help="a gf DiffusionModule checkpoint to score side by side")
    p.add_argument("--gf-ddim-eps", choices=("raw", "from_x1"), default="raw",
                   help="the DDIM convention of gf's own rows (raw: as diffusers keeps the eps after clipping)")
    p.add_argument("--guidance", default="1,2")
    p.add_argument("--sample-steps", type=int, default=20, help="DDIM steps (NFE) for both")
    p.add_argument("--num-samples", type=int, default=500)
    p.add_argument("--classifier", default=str(ROOT / "results/classifiers/mnist5k_cnn.pt"))
    p.add_argument("--ref-num", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "results/image/diffusers_crosscheck"))
    p.add_argument("--no-train", action="store_true",
                   help="skip the diffusers-trained net; only score --gf-ckpt under gf's and diffusers' DDIM")
    args = p.parse_args(argv)
    cfg = config_values(Path(args.config))
    if args.no_train and not args.gf_ckpt:
        p.error("--no-train needs --gf-ckpt")
    t0 = time.time()
    if args.no_train:
        net, dm = None, MNISTDataModule(batch_size=cfg["batch_size"], seed=0)
        dm.setup()
    else:
        net, dm = train(cfg, args.steps)
    train_s = time.time() - t0
    ext = ClassifierFeatures(args.classifier)
    ref = reference_stats(ext, dm.train_x[: args.ref_num], "mnist5k-train", ROOT / "results/fid_refs")[:3]
    labels = torch.arange(args.num_samples) % 10
    ws = [float(v) for v in args.guidance.split(",")]
    common = {"train_steps": args.steps, "nfe": args.sample_steps, "num_samples": args.num_samples,
              "reference": f"mnist5k-train[:{args.ref_num}]", "seed": args.seed}
    rows = []
    for w in ws if net is not None else []:
        x = sample_ddim(net, labels, w, args.sample_steps, args.seed)
        rows.append({"impl": "diffusers DDPMScheduler+DDIMScheduler", "guidance": w, **common,
                     **score(x, labels, ext, ref, args.classifier), "train_s": round(train_s)})
        print(format_table(rows[-1:]), flush=True)
    if args.gf_ckpt:
        module = load_module(args.gf_ckpt, device="cpu")
        # like for like with diffusers' DDIMScheduler(clip_sample=True), which keeps the net's eps after clipping
        # (gf's default is ADM's from_x1: README "DDIM's clipping convention"); --gf-ddim-eps from_x1 for gf's own
        spec = module.default_spec().replace(ddim_eps=args.gf_ddim_eps)  # the checkpoint's clip_x1
        res = sample_sweep(module, ws, labels, steps=args.sample_steps, solver="ddim", seed=args.seed, batch_size=250,
                           spec=spec)
        for i, w in enumerate(ws):
            rows.append({"impl": f"gf DiffusionModule ({Path(args.gf_ckpt).name})", "guidance": w, **common,
                         "ddim_eps": spec.ddim_eps, "clip_x1": spec.clip_x1,
                         **score(res.samples[i], labels, ext, ref, args.classifier)})
            print(format_table(rows[-1:]), flush=True)
        # the same gf-trained net under diffusers' DDIM: separates the sampler from the training
        for w in ws:
            x = sample_ddim(module.net, labels, w, args.sample_steps, args.seed)
            rows.append({"impl": f"gf-trained net + diffusers DDIMScheduler ({Path(args.gf_ckpt).name})",
                         "guidance": w, **common, **score(x, labels, ext, ref, args.classifier)})
            print(format_table(rows[-1:]), flush=True)
    write_table(rows, args.out)
    print(format_table(rows, ["impl", "train_steps", "guidance", "nfe", "num_samples", "fd", "agreement"]))
    Path(args.out + "_config.json").write_text(json.dumps({"config": args.config, **cfg}, indent=2))
    return rows


if __name__ == "__main__":
    main()
