"""precision: auto -- bf16 where the device runs it natively, fp32 elsewhere; sample precision follows the trainer."""

import pytest
import torch

from gf import precision as P
from gf.module import GuidedFlowModule
from gf.trainer import GFTrainer
from tests.test_module import small_net


@pytest.mark.parametrize("flags, native", [
    ("flags\t\t: fpu avx512f avx512_bf16", True), ("flags\t\t: fpu amx_bf16 amx_tile", True),
    ("flags\t\t: fpu avx2 fma", False), ("Features\t: fp asimd bf16 sve", True), ("Features\t: fp asimd", False),
])
def test_cpu_native_bf16_reads_the_flags(tmp_path, flags, native):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\n{flags}\n")
    assert P.cpu_native_bf16(str(info)) is native
    assert P.cpu_native_bf16(str(tmp_path / "missing")) is None


@pytest.mark.parametrize("native", [True, False])
def test_auto_resolves_by_the_device(monkeypatch, native):
    monkeypatch.setattr(P, "cpu_native_bf16", lambda: native)
    resolved, why = P.resolve_training_precision("auto", "cpu")
    assert resolved == ("bf16-mixed" if native else "32-true")
    assert ("emulated" in why) != native
    assert P.resolve_sample_precision("auto", "cpu") == ("bf16" if native else "32")
    assert P.resolve_training_precision("16-mixed", "cpu") == ("16-mixed", "")
    assert P.resolve_sample_precision(None, "cpu") == "32" and P.resolve_sample_precision("bf16", "cpu") == "bf16"


@pytest.mark.parametrize("native", [True, False])
def test_trainer_auto_and_the_module_following_it(monkeypatch, tmp_path, native):
    from datamodules.toy2d import Toy2DMixtureDataModule

    monkeypatch.setattr(P, "cpu_native_bf16", lambda: native)
    trainer = GFTrainer(precision="auto", accelerator="cpu", max_steps=2, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, default_root_dir=tmp_path)
    expect = "bf16-mixed" if native else "32-true"
    assert trainer.precision == expect and trainer.gf_precision["resolved"] == expect
    module = GuidedFlowModule(small_net())
    assert module.sample_precision is None and module.default_spec().precision == "32"  # unset, no fit: fp32
    trainer.fit(module, datamodule=Toy2DMixtureDataModule(num_train=128, num_val=32, batch_size=32))
    # precision: auto -> the module samples with auto too, resolved per device (a GPU run evaluated on a CPU)
    assert module.sample_precision == "auto" == module.hparams["sampling"]["precision"] == module.sampling.precision
    assert module.default_spec().precision == ("bf16" if native else "32")
    trainer.save_checkpoint(tmp_path / "x.ckpt")
    ckpt = torch.load(tmp_path / "x.ckpt", weights_only=False)
    assert ckpt["gf_precision"]["trainer"] == expect and ckpt["gf_precision"]["requested"] == "auto"
    assert ckpt["gf_precision"]["sample"] == "auto"
    assert GuidedFlowModule.load_from_checkpoint(tmp_path / "x.ckpt").sample_precision == "auto"


def test_an_explicit_sample_precision_is_kept_and_an_explicit_trainer_is_followed(tmp_path):
    from datamodules.toy2d import Toy2DMixtureDataModule

    def fit(module, precision):
        GFTrainer(precision=precision, accelerator="cpu", max_steps=1, logger=False, enable_progress_bar=False,
                  enable_model_summary=False, limit_val_batches=0, default_root_dir=tmp_path).fit(
            module, datamodule=Toy2DMixtureDataModule(num_train=64, num_val=32, batch_size=32))
        return module.sample_precision

    assert fit(GuidedFlowModule(small_net(), sampling={"precision": "bf16"}), "32-true") == "bf16"
    assert fit(GuidedFlowModule(small_net()), "32-true") == "32"
    with pytest.raises(ValueError, match="GuidedFlowModule sampling.precision: sample precision must be one of 32, "
                                         "bf16, auto"):
        GuidedFlowModule(small_net(), sampling={"precision": "16"})
