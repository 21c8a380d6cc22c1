"""Every input error is one line ``gf <cmd>: <message>  (GF_DEBUG=1 shows the traceback)``, naming the file, the
key and what was expected vs found; no traceback unless ``GF_DEBUG=1``.

The first part checks the pieces in process (fast); the second runs each case through the real ``gf`` command.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gf.errors import GFError, one_line, reporting_errors

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


# --- in process ------------------------------------------------------------------------------------------------


def test_reporting_errors_prints_one_line_and_exits_1(capsys, monkeypatch):
    monkeypatch.delenv("GF_DEBUG", raising=False)
    with pytest.raises(SystemExit) as e:
        with reporting_errors("gf test"):
            raise KeyError("data.npz: missing key 'labels'")
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert err == "gf test: data.npz: missing key 'labels'  (GF_DEBUG=1 shows the traceback)\n"
    monkeypatch.setenv("GF_DEBUG", "1")
    with pytest.raises(KeyError):
        with reporting_errors("gf test"):
            raise KeyError("x")
    with pytest.raises(RuntimeError):  # not an input error: the traceback stays
        with reporting_errors("gf test"):
            raise RuntimeError("a bug")


def test_one_line_joins_lines_and_names_the_file():
    assert one_line(ValueError("a\n  b\n")) == "a b"
    assert one_line(FileNotFoundError(2, "No such file or directory", "x.ckpt")) == \
        "[Errno 2] No such file or directory: 'x.ckpt'"
    assert one_line(KeyError("a.npz: missing key 'data'")) == "a.npz: missing key 'data'"  # without repr quotes


def test_hardware_check_says_what_the_config_wants_and_how_to_run_here(monkeypatch):
    from gf import hardware

    cfg = {"trainer": {"accelerator": "gpu", "devices": 8, "num_nodes": 1, "strategy": "ddp",
                       "precision": "bf16-mixed", "accumulate_grad_batches": 1},
           "data": {"init_args": {"batch_size": 256}}}
    monkeypatch.setattr(hardware, "available_gpus", lambda acc: 0)
    with pytest.raises(GFError) as e:
        hardware.check_hardware(cfg, "fit", ["my.yaml"])
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("my.yaml wants trainer.accelerator=gpu, trainer.devices=8")
    assert "global batch 8 x 256 = 2048" in msg and "no CUDA GPU" in msg
    assert ("gf fit -c my.yaml --trainer.accelerator cpu --trainer.devices 1 --trainer.strategy auto "
            "--trainer.precision 32-true --data.init_args.batch_size 8") in msg
    assert "Training on many nodes" in msg
    monkeypatch.setattr(hardware, "available_gpus", lambda acc: 2)  # fewer GPUs: the same global batch
    with pytest.raises(GFError, match="--trainer.devices 2 --trainer.num_nodes 1 --trainer.accumulate_grad_batches 4"):
        hardware.check_hardware(cfg, "fit", ["my.yaml"])
    monkeypatch.setattr(hardware, "available_gpus", lambda acc: 8)
    hardware.check_hardware(cfg, "fit", ["my.yaml"])  # enough


def test_hardware_check_multi_node_without_a_launcher(monkeypatch):
    from gf import hardware

    for v in hardware.LAUNCHER_ENV:
        monkeypatch.delenv(v, raising=False)
    cfg = {"trainer": {"accelerator": "cpu", "devices": 1, "num_nodes": 4}}
    with pytest.raises(GFError, match="torchrun --nnodes 4.*--trainer.num_nodes 1 --trainer.accumulate_grad_batches 4"):
        hardware.check_hardware(cfg)
    monkeypatch.setenv("SLURM_NTASKS", "4")
    hardware.check_hardware(cfg)


def test_hardware_check_warns_of_emulated_bf16_on_a_cpu(monkeypatch, tmp_path, capsys):
    from gf import hardware

    with_bf16, without = tmp_path / "a", tmp_path / "b"
    with_bf16.write_text("processor: 0\nflags\t\t: fpu avx512f avx512_bf16 avx512_vnni\n")
    without.write_text("processor: 0\nflags\t\t: fpu avx2 fma\n")
    assert hardware.cpu_native_bf16(str(with_bf16)) is True
    assert hardware.cpu_native_bf16(str(without)) is False
    assert hardware.cpu_native_bf16(str(tmp_path / "missing")) is None
    cfg = {"trainer": {"accelerator": "cpu", "devices": 1, "precision": "bf16-mixed"}}
    for native, warned in ((False, True), (True, False), (None, False)):
        monkeypatch.setattr(hardware, "cpu_native_bf16", lambda native=native: native)
        hardware.check_hardware(cfg, "fit", ["my.yaml"])
        err = capsys.readouterr().err
        assert (("bf16 is emulated" in err and "--trainer.precision 32-true" in err) if warned else err == "")


@pytest.mark.parametrize("devices, expected", [("auto", (None, 1)), (-1, (None, 1)), (8, (8, 8)), ("2", (2, 2)),
                                               ([0, 3], (2, 4)), ("1,2", (2, 3))])
def test_wanted_devices(devices, expected):
    from gf.hardware import wanted_devices

    assert wanted_devices(devices) == expected


@pytest.mark.parametrize("spec", ["nan", "inf", "-inf", float("nan"), "interval:nan:0.2:0.8", "linear:1:inf"])
def test_guidance_must_be_finite(spec):
    from gf.guidance.schedules import parse_guidance

    with pytest.raises(ValueError, match="must be a finite number"):
        parse_guidance(spec)


def test_negative_and_fractional_guidance_are_allowed():
    from gf.guidance.schedules import parse_guidance

    assert parse_guidance("-1") == -1.0 and parse_guidance(0.5) == 0.5


@pytest.mark.parametrize("steps", [0, -3, 2.5, "10", True, None])
def test_steps_must_be_positive_integers(steps):
    from gf.sampling.ode import check_steps, odeint

    with pytest.raises(ValueError, match="integer >= 1|needs steps >= 1"):
        odeint(lambda t, x: x, torch.zeros(2, 1), "euler", steps=steps)
    if steps is not None:
        with pytest.raises(ValueError, match="integer >= 1"):
            check_steps(steps)
    assert check_steps(10.0) == 10


def test_unknown_solver_lists_the_known_ones():
    from gf.diffusion import DiffusionModule
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    net = MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1)
    with pytest.raises(ValueError, match="GuidedFlowModule sampling.solver: unknown solver 'rk99'; known solvers: "
                                         "euler, midpoint, heun, rk4, dopri5"):
        GuidedFlowModule(net, sampling={"solver": "rk99"})
    with pytest.raises(ValueError, match="GuidedFlowModule sampling.steps: steps of 'euler' must be an integer >= 1, "
                                         "got 0"):
        GuidedFlowModule(net, sampling={"steps": 0})
    with pytest.raises(ValueError, match="GuidedFlowModule sampling: SampleSpec has no field"):
        GuidedFlowModule(net, sampling={"sample_steps": 5})  # a misspelled field is refused, not ignored
    module = DiffusionModule(net, sampling={"solver": "ddim"})
    with pytest.raises(ValueError, match="unknown solver 'rk99'; known solvers: euler, .*, ancestral, ddpm, ddim, sde"):
        module.sample(cond=torch.zeros(2, dtype=torch.long), shape=(2,), solver="rk99")


def test_ddpm_steps_beyond_the_trained_knots():
    from gf.diffusion import DiffusionModule
    from gf.nets import MLPVelocityNet
    from gf.paths import CosineDiffusionScheduler

    module = DiffusionModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1),
                             scheduler=CosineDiffusionScheduler(num_timesteps=20), sampling={"steps": 5})
    cond = torch.zeros(2, dtype=torch.long)
    assert module.sample(cond=cond, shape=(2,), steps=20, solver="ddpm").shape == (2, 2)
    with pytest.raises(ValueError, match=r"ddim steps=21, but the model was trained on 20 diffusion steps .*1\.\.20"):
        module.sample(cond=cond, shape=(2,), steps=21, solver="ddim")


def test_npz_of_the_wrong_format_names_file_and_key(tmp_path):
    from datamodules.imagenet64 import ImageNet64DataModule, read_npz_batch

    text = tmp_path / "train_data_batch_1.npz"
    text.write_text("not an archive\n")
    with pytest.raises(ValueError, match=r"train_data_batch_1.npz: not an npz file .* keys 'data' and 'labels'"):
        read_npz_batch(text)
    npy = tmp_path / "a.npz"
    with open(npy, "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(ValueError, match="a.npz: a .npy array, not an npz archive"):
        read_npz_batch(npy)
    nolabels = tmp_path / "b.npz"
    np.savez(nolabels, data=np.zeros((2, 12288), np.uint8))
    with pytest.raises(KeyError, match=r"b.npz: missing key\(s\) \['labels'\]"):
        read_npz_batch(nolabels)
    cut = tmp_path / "c.npz"
    cut.write_bytes(nolabels.read_bytes()[:200])
    with pytest.raises(ValueError, match="c.npz: not a readable npz file, truncated or corrupted"):
        read_npz_batch(cut)
    with pytest.raises(FileNotFoundError) as e:
        ImageNet64DataModule(str(tmp_path / "none")).setup("fit")
    msg = str(e.value)
    assert "train_data_batch_1.npz" in msg and "image-net.org" in msg and "--data.init_args.root" in msg
    assert "Chrabaszcz" in msg and "val_data.npz" in msg


def test_d4rl_and_manifest_errors_name_file_and_key(tmp_path):
    import h5py

    from datamodules.d4rl import read_d4rl_hdf5
    from datamodules.mel import read_manifest

    h5 = tmp_path / "hopper.hdf5"
    with h5py.File(h5, "w") as f:
        f["actions"] = np.zeros((3, 2), np.float32)
    with pytest.raises(KeyError, match="hopper.hdf5: missing dataset 'observations'"):
        read_d4rl_hdf5(str(h5))
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("id=1 text=hello\n")
    with pytest.raises(ValueError, match="m.jsonl line 1: not valid JSON"):
        read_manifest(manifest)


def test_config_errors_in_one_line(tmp_path):
    """jsonargparse's error tree becomes one line that names the key, where it was given and what is accepted."""
    from gf.cli import GFCLI
    from gf.config_errors import ConfigError

    bad = tmp_path / "bad.yaml"
    bad.write_text((CONFIGS / "toy2d.yaml").read_text().replace("      width: 128", "      widht: 128"))
    line = next(n for n, text in enumerate(bad.read_text().splitlines(), 1) if "widht" in text)
    with pytest.raises(ConfigError) as e:
        GFCLI(args=["fit", "-c", str(bad)], run=False)
    assert str(e.value) == (f"{bad} line {line}: model.init_args.net.init_args.widht: unknown key; did you mean "
                            "'width'? gf.nets.MLPVelocityNet takes: dim, num_classes, width, depth, two_time")
    with pytest.raises(ConfigError, match=r"^--trainer.max_steps \(command line\): expected int, found 'abc'$"):
        GFCLI(args=["fit", "-c", str(CONFIGS / "toy2d.yaml"), "--trainer.max_steps", "abc"], run=False)


def test_class_path_override_rewrites_to_the_whole_spec(tmp_path, capsys):
    from gf.class_path_override import rewrite_class_path_overrides
    from gf.module import GuidedFlowModule

    cfg = str(CONFIGS / "toy2d.yaml")
    argv = ["fit", "-c", cfg, "--model.init_args.sampling.steps", "7", "--model.class_path", "DiffusionModule", "--x"]
    import gf.diffusion  # noqa: F401  (a bare class name resolves among imported subclasses)

    out = rewrite_class_path_overrides(argv, {"model": GuidedFlowModule})
    assert out[:3] == argv[:3] and out[3] == "--model" and out[5:] == ["--model.init_args.sampling.steps", "7", "--x"]
    spec = json.loads(out[4])
    assert spec["class_path"] == "gf.diffusion.DiffusionModule" and spec["prior_init_args"] == "discard"
    assert spec["init_args"]["net"]["init_args"]["num_classes"] == "${.....data.init_args.num_components}"
    assert capsys.readouterr().err == ""  # DiffusionModule takes every init_arg of the config: nothing dropped
    assert rewrite_class_path_overrides(["fit", "-c", cfg, "--model.class_path", "gf.module.GuidedFlowModule"]) == \
        ["fit", "-c", cfg, "--model.class_path", "gf.module.GuidedFlowModule"]  # the same class: unchanged


# --- through the gf command -------------------------------------------------------------------------------------


def gf(*args, cwd, env=None):
    base = {k: v for k, v in os.environ.items() if k != "GF_DEBUG"}
    env = {**base, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", "GF_NUM_THREADS": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "gf.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=env, timeout=600)


def error_line(proc, prog: str, code: int = 1, alone: bool = True) -> str:
    """The one ``prog: ...`` line of a failed command (``alone``: nothing else on stderr)."""
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith(prog + ":")]
    assert len(lines) == 1, proc.stderr
    if alone:
        assert proc.stderr.strip() == lines[0], proc.stderr
    assert "(GF_DEBUG=1 shows the traceback)" in lines[0] or "--help lists the options" in lines[0]
    return lines[0]


TINY_MODEL = """\
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 1
  logger: false
  enable_checkpointing: false
  enable_progress_bar: false
  default_root_dir: run
model:
  class_path: gf.module.GuidedFlowModule
  init_args:
    net:
      class_path: gf.nets.MLPVelocityNet
      init_args: {dim: 2, num_classes: 3, width: 8, depth: 1}
"""


@pytest.mark.slow
def test_cli_unknown_config_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text((CONFIGS / "toy2d.yaml").read_text().replace("p_uncond:", "p_uncnd:"))
    line = error_line(gf("fit", "-c", bad, cwd=tmp_path), "gf fit", code=2)
    n = next(i for i, text in enumerate(bad.read_text().splitlines(), 1) if "p_uncnd" in text)
    assert f"{bad} line {n}: model.init_args.p_uncnd: unknown key; did you mean 'p_uncond'?" in line
    assert "gf.module.GuidedFlowModule takes: net, scheduler, p_uncond," in line


@pytest.mark.slow
def test_cli_unknown_option(tmp_path):
    line = error_line(gf("fit", "-c", CONFIGS / "toy2d.yaml", "--trainer.max_stepz", 3, cwd=tmp_path), "gf fit",
                      code=2)
    assert "--trainer.max_stepz (command line): unknown option; did you mean 'max_steps'" in line


@pytest.mark.slow
@pytest.mark.parametrize("case", ["text", "no_labels"])
def test_cli_imagenet_file_of_the_wrong_format(tmp_path, case):
    root = tmp_path / "imagenet64"
    root.mkdir()
    bad = root / "train_data_batch_1.npz"
    if case == "text":
        bad.write_text("this is not an npz\n")
    else:
        np.savez(bad, data=np.zeros((2, 12288), np.uint8))
    np.savez(root / "val_data.npz", data=np.zeros((2, 12288), np.uint8), labels=np.ones(2, np.int64))
    (tmp_path / "c.yaml").write_text(TINY_MODEL + f"""\
data:
  class_path: datamodules.imagenet64.ImageNet64DataModule
  init_args: {{root: {root}, batch_size: 2, num_workers: 0, train_files: [train_data_batch_1.npz]}}
""")
    line = error_line(gf("fit", "-c", "c.yaml", cwd=tmp_path), "gf fit", alone=False)
    assert f"{bad}: " in line
    assert ("not an npz file" if case == "text" else "missing key(s) ['labels']") in line


@pytest.mark.slow
def test_cli_d4rl_file_without_observations(tmp_path):
    import h5py

    h5 = tmp_path / "hopper-medium-v2.hdf5"
    with h5py.File(h5, "w") as f:
        f["actions"] = np.zeros((3, 2), np.float32)
    (tmp_path / "c.yaml").write_text(TINY_MODEL + f"""\
data:
  class_path: datamodules.d4rl.D4RLDataModule
  init_args: {{path: {h5}, horizon: 4, batch_size: 2}}
""")
    line = error_line(gf("fit", "-c", "c.yaml", cwd=tmp_path), "gf fit", alone=False)
    assert f"{h5}: missing dataset 'observations'" in line


@pytest.mark.slow
def test_cli_manifest_line_that_is_not_json(tmp_path):
    manifest = tmp_path / "m.jsonl"
    manifest.write_text('not json\n')
    (tmp_path / "c.yaml").write_text(TINY_MODEL + f"""\
data:
  class_path: datamodules.mel.MelDataModule
  init_args: {{manifest: {manifest}}}
""")
    line = error_line(gf("fit", "-c", "c.yaml", cwd=tmp_path), "gf fit", alone=False)
    assert f"{manifest} line 1: not valid JSON" in line


@pytest.mark.slow
@pytest.mark.parametrize("option, message", [
    (["--guidance", "nan"], "argument --guidance: guidance weight 'nan' must be a finite number"),
    (["--steps", "0"], "argument --steps: expected comma-separated integers >= 1, got '0'"),
    (["--solver", "rk99"], "argument --solver: unknown solver 'rk99'; known solvers: euler, midpoint"),
])
def test_cli_sample_options_out_of_range(tmp_path, option, message):
    line = error_line(gf("sample", "--ckpt", tmp_path / "none.ckpt", *option, cwd=tmp_path), "gf sample", code=2)
    assert message in line


@pytest.mark.slow
def test_cli_config_values_out_of_range(tmp_path):
    cfg = CONFIGS / "toy2d.yaml"
    line = error_line(gf("fit", "-c", cfg, "--model.init_args.sampling.guidance", "nan", "--trainer.max_steps", 1,
                         cwd=tmp_path), "gf fit", alone=False)
    assert "model (gf.module.GuidedFlowModule): GuidedFlowModule sampling.guidance: guidance weight 'nan' must be " \
           "a finite number" in line and "Union" not in line
    line = error_line(gf("fit", "-c", cfg, "--model.init_args.sampling.solver", "rk99", "--trainer.max_steps", 1,
                         cwd=tmp_path), "gf fit", alone=False)
    assert "sampling.solver: unknown solver 'rk99'; known solvers: euler" in line and "Union" not in line
    line = error_line(gf("fit", "-c", cfg, "--data.init_args.std", "-1", cwd=tmp_path), "gf fit", alone=False)
    assert line.startswith("gf fit: data (datamodules.toy2d.Toy2DMixtureDataModule): std must be > 0, got -1.0")


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.device_count() >= 8, reason="this machine has the 8 GPUs the config wants")
def test_cli_imagenet_config_on_a_machine_without_8_gpus(tmp_path):
    cfg = CONFIGS / "imagenet64_fmot.yaml"
    line = error_line(gf("fit", "-c", cfg, cwd=tmp_path), "gf fit")
    assert f"{cfg} wants trainer.accelerator=gpu, trainer.devices=8 x trainer.num_nodes=1 (strategy ddp, " \
           "precision auto, global batch 8 x 256 = 2048)" in line
    if torch.cuda.device_count() == 0:
        assert (f"gf fit -c {cfg} --trainer.accelerator cpu --trainer.devices 1 --trainer.strategy auto "
                "--trainer.precision 32-true --data.init_args.batch_size 8") in line
    assert "MisconfigurationException" not in line
    debug = gf("fit", "-c", cfg, cwd=tmp_path, env={"GF_DEBUG": "1"})
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "GFError" in debug.stderr


TINY_UNET = ["--model.init_args.net.init_args.model_channels", 8, "--model.init_args.net.init_args.num_res_blocks", 1,
             "--model.init_args.net.init_args.channel_mult", "[1]",
             "--model.init_args.net.init_args.attention_resolutions", "[]",
             "--model.init_args.net.init_args.num_head_channels", 8]


@pytest.mark.slow
def test_cli_imagenet_config_without_data_inside_ddp(tmp_path):
    """The user's second try: the CPU overrides, no data, two DDP ranks: one line from rank 0, no [rank0] traceback."""
    proc = gf("fit", "-c", CONFIGS / "imagenet64_fmot.yaml", "--trainer.accelerator", "cpu", "--trainer.devices", 2,
              "--trainer.precision", "32-true", "--trainer.default_root_dir", tmp_path / "run",
              "--data.init_args.num_workers", 0, *TINY_UNET, cwd=tmp_path)
    line = error_line(proc, "gf fit", alone=False)
    assert "[rank0]:" not in proc.stderr and "[rank1]:" not in proc.stderr  # torch's per-rank traceback prefix
    assert "downsampled-ImageNet file not found: data/imagenet64/train_data_batch_1.npz" in line
    assert "image-net.org" in line and "--data.init_args.root" in line and "Imagenet64_train_part1_npz" in line


@pytest.mark.slow
def test_cli_checkpoint_errors_are_one_line(tmp_path):
    line = error_line(gf("sample", "--ckpt", tmp_path / "none.ckpt", cwd=tmp_path), "gf sample")
    assert "none.ckpt" in line
    bad = tmp_path / "bad.ckpt"
    bad.write_text("not a checkpoint\n")
    line = error_line(gf("sample", "--ckpt", bad, cwd=tmp_path), "gf sample")
    assert "bad.ckpt" in line


@pytest.mark.slow
@pytest.mark.parametrize("config", ["toy2d.yaml", "mnist_fmot.yaml"])
def test_cli_model_class_path_override_keeps_the_net(tmp_path, config):
    proc = gf("fit", "-c", CONFIGS / config, "--model.class_path", "gf.diffusion.DiffusionModule", "--print_config",
              *(["--data.init_args.num_components", 5] if config == "toy2d.yaml" else []), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    model = proc.stdout.split("\nmodel:\n", 1)[1].split("\ndata:\n", 1)[0]
    assert "class_path: gf.diffusion.DiffusionModule" in model and "net: null" not in model
    assert ("num_classes: 5" if config == "toy2d.yaml" else "num_classes: 10") in model  # interpolations resolved


@pytest.mark.slow
def test_cli_model_class_path_override_trains_ddpm(tmp_path):
    gf_proc = gf("fit", "-c", CONFIGS / "toy2d.yaml", "--model.class_path", "gf.diffusion.DiffusionModule",
                 "--trainer.max_steps", 3, "--data.init_args.num_train", 500, "--trainer.default_root_dir",
                 tmp_path / "run", cwd=tmp_path)
    assert gf_proc.returncode == 0, gf_proc.stderr
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=True)
    hp = ckpt["hyper_parameters"]
    assert hp["_class_path"] == "gf.diffusion.DiffusionModule" and hp["net"]["class_path"] == "gf.nets.MLPVelocityNet"
    assert hp["net"]["init_args"]["num_classes"] == 3


@pytest.mark.parametrize("exc, printed", [
    (ValueError("shard s-3.tar: bad sample"), True),  # met by one rank only: never silent
    (FileNotFoundError("data/x.npz not found"), False),  # every rank meets it: rank 0's line says it
])
def test_other_ranks_print_errors_that_are_their_own(monkeypatch, capsys, exc, printed):
    import gf.errors as errors

    monkeypatch.setattr(errors, "_rank", lambda: 3)
    with pytest.raises(SystemExit) as e:
        with errors.reporting_errors("gf fit"):
            raise exc
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert (f"[rank 3] gf fit: {exc}" in err) == printed
    assert ("Traceback" not in err) and (printed or err == "")
