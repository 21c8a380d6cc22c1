"""A newcomer's traps: missing data name the tool that makes it, a failed run leaves no empty folders, gf sample
refuses guidance it cannot apply, and every tool script answers --help without writing anything."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from tests.test_cli import ROOT, gf

TOOLS = sorted(p.name for p in (ROOT / "tools").glob("*.py"))


def test_missing_d4rl_file_names_the_tool_and_the_sources():
    from datamodules.d4rl import read_d4rl_hdf5

    with pytest.raises(FileNotFoundError) as e:
        read_d4rl_hdf5("data/d4rl/walker2d-medium-replay-s3.hdf5")
    msg = str(e.value)
    assert "python tools/make_d4rl_dataset.py --env Walker2d-v5 --kind medium-replay --seed 3" in msg
    assert "hopper-medium-v2.hdf5" in msg and "minari:mujoco/hopper/medium-v0" in msg


def test_missing_tts_manifest_names_the_tool_and_the_sources(tmp_path):
    from datamodules.mel import read_manifest

    with pytest.raises(FileNotFoundError) as e:
        read_manifest(tmp_path / "corpus" / "manifest.jsonl")
    msg = str(e.value)
    assert f"python tools/make_tts_corpus.py --out {tmp_path / 'corpus'}" in msg
    assert "LibriSpeech" in msg and "Montreal Forced Aligner" in msg and "textgrid_dir" in msg


def test_a_fit_that_fails_before_its_first_step_leaves_no_folders(tmp_path):
    proc = gf("fit", "-c", ROOT / "configs" / "d4rl" / "hopper_medium_flow_cpu.yaml", cwd=tmp_path, check=False)
    assert proc.returncode != 0 and "make_d4rl_dataset.py" in proc.stderr
    assert not (tmp_path / "runs").exists(), list(tmp_path.rglob("*"))
    keep = tmp_path / "runs" / "d4rl" / "hopper_medium_flow_cpu"
    keep.mkdir(parents=True)
    (keep / "notes.txt").write_text("mine")  # what was there before the run stays
    gf("fit", "-c", ROOT / "configs" / "d4rl" / "hopper_medium_flow_cpu.yaml", cwd=tmp_path, check=False)
    assert sorted(p.name for p in keep.iterdir()) == ["notes.txt"]


def test_gf_sample_refuses_guidance_it_cannot_apply(tmp_path):
    from gf.module import GuidedFlowModule
    from gf.nets import TemporalUNet
    from gf.nets.base import condition_kind
    from tests.test_unet import tiny

    torch.manual_seed(0)
    module = GuidedFlowModule(TemporalUNet(5, 8, 8, (1, 2)), data_shape=[8, 5])
    path = tmp_path / "vector.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": "2.6.6", "global_step": 0, "gf_data_shape": [8, 5]}, path)
    proc = gf("sample", "--ckpt", path, "--num-samples", 2, "--out", tmp_path / "s.pt", cwd=tmp_path, check=False)
    assert proc.returncode != 0 and "takes a vector condition" in proc.stderr and "--task" in proc.stderr
    assert not (tmp_path / "s.pt").exists()
    gf("sample", "--ckpt", path, "--num-samples", 2, "--guidance", "0", "--steps", 1, "--out", tmp_path / "s.pt",
       cwd=tmp_path)  # the unconditional model, asked for
    assert condition_kind(tiny(num_classes=None)) == "none" and condition_kind(tiny()) == "class"
    assert condition_kind(torch.nn.Linear(2, 2)) == "unknown"


@pytest.mark.parametrize("tool", TOOLS)
def test_every_tool_answers_help_and_writes_nothing(tool, tmp_path):
    before = {p for p in ROOT.rglob("*") if ".git" not in p.parts and ".venv" not in p.parts
              and "__pycache__" not in p.parts and ".pytest_cache" not in p.parts}
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / tool), "--help"], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "usage" in proc.stdout.lower()
    after = {p for p in ROOT.rglob("*") if ".git" not in p.parts and ".venv" not in p.parts
             and "__pycache__" not in p.parts and ".pytest_cache" not in p.parts}
    assert after <= before | {p for p in after if "runs" in p.parts or "data" in p.parts}
    assert not list(tmp_path.iterdir())
