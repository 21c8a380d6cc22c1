"""Checkpoints: atomic writes (a kill during a save), safe loading (a malicious pickle), one-line errors."""

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from gf.checkpoint import CheckpointError, CheckpointNotFoundError, check_state_dict, read_checkpoint, resolve_checkpoint
from gf.checkpoint_io import AtomicCheckpointIO, with_atomic_checkpoint_io

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "toy2d.yaml"
TINY = ["--trainer.max_steps", 20, "--data.init_args.num_train", 500, "--trainer.logger", "false"]


def gf(*args, cwd, env=None):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", "GF_NUM_THREADS": "1", **(env or {})}
    env.pop("GF_DEBUG", None)
    env.pop("GF_TRUST_CHECKPOINT", None)
    return subprocess.run([sys.executable, "-m", "gf.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=env, timeout=600)


def assert_one_line_error(proc, *words):
    """Exit code != 0, no traceback, and the last stderr line holds every word."""
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    for w in words:
        assert str(w) in last, (w, last)
    return last


def lightning_ckpt(step, n=20_000):
    return {"state_dict": {"w": torch.full((n,), float(step))}, "pytorch-lightning_version": "2.6.6",
            "global_step": step}


# ----------------------------------------------------------------------------------------- atomic writes
KILL_DURING_SAVE = textwrap.dedent("""
    import io, os, shutil, signal, sys
    import torch
    from lightning.pytorch.plugins.io import TorchCheckpointIO
    from gf.checkpoint_io import AtomicCheckpointIO

    mode, path = sys.argv[1], sys.argv[2]
    new = {"state_dict": {"w": torch.full((20000,), 2.0)}, "pytorch-lightning_version": "2.6.6", "global_step": 2}

    def die_half_written(f, data):
        f.write(data[: len(data) // 2])
        f.flush()
        os.fsync(f.fileno())
        os.kill(os.getpid(), signal.SIGKILL)

    real_save = torch.save

    def half_save(obj, f, *a, **k):  # the write of the checkpoint file is cut off half-way
        buf = io.BytesIO()
        real_save(obj, buf, *a, **k)
        if isinstance(f, io.BytesIO):  # an in-memory buffer is not a file: nothing to cut off
            return real_save(obj, f, *a, **k)
        if isinstance(f, (str, os.PathLike)):
            f = open(f, "wb")
        die_half_written(f, buf.getvalue())

    def half_copy(src, dst, *a, **k):  # the copy of the finished temp file onto the checkpoint is cut off
        with open(src, "rb") as s, open(dst, "wb") as d:
            die_half_written(d, s.read())

    torch.save = half_save
    if mode == "atomic":
        AtomicCheckpointIO().save_checkpoint(new, path)
    elif mode == "direct":  # what a writer without temp file + rename does
        torch.save(new, path)
    elif mode == "lightning":  # Lightning's TorchCheckpointIO, its temp dir (TMPDIR) on another filesystem
        shutil.copyfile = half_copy
        TorchCheckpointIO().save_checkpoint(new, path)
    print("the save finished: the kill did not happen", flush=True)
""")


def kill_during_save(mode, path, env=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore", **(env or {})}
    proc = subprocess.run([sys.executable, "-c", KILL_DURING_SAVE, mode, str(path)], cwd=ROOT, capture_output=True,
                          text=True, env=env, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stdout + proc.stderr


def test_a_kill_during_an_atomic_save_leaves_the_previous_checkpoint(tmp_path):
    last = tmp_path / "checkpoints" / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint(lightning_ckpt(1), last)
    kill_during_save("atomic", last)
    ckpt = read_checkpoint(last)  # intact and loadable: the previous save
    assert ckpt["global_step"] == 1 and torch.equal(ckpt["state_dict"]["w"], torch.full((20_000,), 1.0))
    partial = [p for p in last.parent.iterdir() if p != last]
    assert len(partial) == 1 and partial[0].name.startswith(".last.ckpt.partial-")  # the kill came mid-write
    assert 0 < partial[0].stat().st_size < last.stat().st_size
    assert resolve_checkpoint(last.parent) == last  # gf sample --ckpt DIR does not pick the partial file
    # the next save replaces the checkpoint and removes the dead process's partial file
    AtomicCheckpointIO().save_checkpoint(lightning_ckpt(3), last)
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.ckpt"]
    assert AtomicCheckpointIO().load_checkpoint(last)["global_step"] == 3


def test_the_same_kill_truncates_a_checkpoint_written_in_place(tmp_path):
    """The control: the kill above does cut a write off, so the atomic test can fail."""
    last = tmp_path / "last.ckpt"
    torch.save(lightning_ckpt(1), last)
    kill_during_save("direct", last)
    with pytest.raises(CheckpointError, match=r"last\.ckpt is truncated or corrupted \(\d+ bytes; not a complete"):
        read_checkpoint(last)


def test_lightning_torch_checkpoint_io_is_not_atomic_across_filesystems(tmp_path):
    """Lightning's own TorchCheckpointIO writes to a temp file in TMPDIR and moves it: a copy, when TMPDIR is on
    another filesystem, which a kill truncates (AtomicCheckpointIO keeps its temp file next to the target)."""
    other = Path("/dev/shm")
    if not other.is_dir() or os.stat(other).st_dev == os.stat(tmp_path).st_dev:
        # where /dev/shm is missing or shares the checkpoint's filesystem, Lightning's move is an atomic rename and
        # there is no truncation to show (test_the_same_kill_truncates_a_checkpoint_written_in_place still shows a kill cutting a write there)
        pytest.skip("cannot run here: needs /dev/shm on another filesystem than tmp_path, so that Lightning's "
                    "temp-file move becomes a copy that a kill can cut short")
    tmpdir = other / f"gf-test-{os.getpid()}"
    tmpdir.mkdir(exist_ok=True)
    try:
        last = tmp_path / "last.ckpt"
        torch.save(lightning_ckpt(1), last)
        kill_during_save("lightning", last, env={"TMPDIR": str(tmpdir)})
        with pytest.raises(CheckpointError, match="truncated or corrupted"):
            read_checkpoint(last)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def test_a_failed_save_removes_its_temp_file_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    last = tmp_path / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint(lightning_ckpt(1), last)

    def fail(obj, f, *a, **k):
        f.write(b"PK\x03\x04 half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", fail)
    with pytest.raises(OSError, match="No space left"):
        io.save_checkpoint(lightning_ckpt(2), last)
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]
    monkeypatch.undo()
    assert read_checkpoint(last)["global_step"] == 1


def test_gfcli_installs_the_atomic_plugin_unless_one_is_given(tmp_path, monkeypatch):
    from gf.cli import GFCLI

    monkeypatch.chdir(tmp_path)
    cli = GFCLI(args=["-c", str(CONFIG), "--trainer.logger", "false", "--trainer.accelerator", "cpu"], run=False)
    assert type(cli.trainer.strategy.checkpoint_io) is AtomicCheckpointIO
    own = TorchCheckpointIO()
    assert with_atomic_checkpoint_io([own]) == [own]
    assert [type(p) for p in with_atomic_checkpoint_io(None)] == [AtomicCheckpointIO]


# ----------------------------------------------------------------------------------------- safe loading
class Payload:
    """Unpickling it creates the directory ``marker``: arbitrary code run by loading."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def malicious_checkpoint(tmp_path):
    marker = tmp_path / "PWNED"
    path = tmp_path / "evil.ckpt"
    torch.save({**lightning_ckpt(1), "hyper_parameters": {"x": Payload(marker)}}, path)
    return path, marker


def test_a_malicious_pickle_is_refused_and_not_run(tmp_path, monkeypatch):
    monkeypatch.delenv("GF_TRUST_CHECKPOINT", raising=False)
    path, marker = malicious_checkpoint(tmp_path)
    msg = r"evil\.ckpt holds pickled Python objects \(posix\.mkdir\) that safe loading .* pass --trust-checkpoint"
    with pytest.raises(CheckpointError, match=msg):
        read_checkpoint(path)
    with pytest.raises(CheckpointError, match="--trust-checkpoint"):
        AtomicCheckpointIO().load_checkpoint(path, weights_only=False)  # Lightning's flag does not lift it
    from gf.module import GuidedFlowModule

    with pytest.raises(CheckpointError, match="--trust-checkpoint"):
        GuidedFlowModule.load_from_checkpoint(path)
    assert not marker.exists()
    # trusted, it is unpickled, payload and all (which is why the refusal matters)
    assert read_checkpoint(path, trust=True)["global_step"] == 1 and marker.is_dir()
    marker.rmdir()
    monkeypatch.setenv("GF_TRUST_CHECKPOINT", "1")  # what --trust-checkpoint sets
    assert AtomicCheckpointIO().load_checkpoint(path)["global_step"] == 1 and marker.is_dir()


# ----------------------------------------------------------------------------------------- one-line errors
def test_read_checkpoint_errors_name_the_file_and_the_problem(tmp_path):
    with pytest.raises(CheckpointNotFoundError, match=r"checkpoint not found: .*nope\.ckpt"):
        read_checkpoint(tmp_path / "nope.ckpt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no \.ckpt file in directory .*empty"):
        read_checkpoint(tmp_path / "empty")
    (tmp_path / "zero.ckpt").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"zero\.ckpt is truncated or corrupted \(0 bytes; not a complete"):
        read_checkpoint(tmp_path / "zero.ckpt")
    good = tmp_path / "good.ckpt"
    torch.save(lightning_ckpt(1), good)
    data = bytearray(good.read_bytes())
    start = data.index(b"data.pkl") + 40  # inside the pickle, the zip directory intact
    data[start:start + 16] = b"\xff" * 16
    (tmp_path / "bad_pickle.ckpt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"bad_pickle\.ckpt is truncated or corrupted .*pickle cannot be read"):
        read_checkpoint(tmp_path / "bad_pickle.ckpt")
    torch.save([1, 2], tmp_path / "list.ckpt")
    with pytest.raises(CheckpointError, match=r"list\.ckpt holds a list, not a checkpoint dict"):
        read_checkpoint(tmp_path / "list.ckpt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "plain.ckpt")
    with pytest.raises(CheckpointError, match=r"plain\.ckpt has no key 'state_dict' \(found: weights\)"):
        read_checkpoint(tmp_path / "plain.ckpt")


def test_check_state_dict_names_keys_and_shapes():
    model = {"net.head.weight": torch.zeros(10, 32), "net.head.bias": torch.zeros(10), "net.new": torch.zeros(1)}
    ckpt = {"net.head.weight": torch.zeros(10, 16), "net.head.bias": torch.zeros(10), "net.old": torch.zeros(1)}
    with pytest.raises(CheckpointError) as e:
        check_state_dict(ckpt, model, source="a.ckpt")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("checkpoint a.ckpt is of another model or shape")
    assert "net.head.weight: checkpoint (10, 16) vs model (10, 32)" in msg
    assert "missing from it (net.new)" in msg and "does not have (net.old)" in msg
    with pytest.raises(CheckpointError, match="another shape"):  # shapes count even when not strict
        check_state_dict(ckpt, model, strict=False)
    check_state_dict({"net.old": torch.zeros(1)}, {"net.new": torch.zeros(1)}, strict=False)
    check_state_dict(model, model)


@pytest.fixture(scope="module")
def narrow(tmp_path_factory):
    """A toy2d run of net width 64 (the config says 128) through the real CLI."""
    run = tmp_path_factory.mktemp("narrow")
    proc = gf("fit", "-c", CONFIG, *TINY, "--model.init_args.net.init_args.width", 64,
              "--trainer.default_root_dir", run, cwd=run)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return run


@pytest.mark.slow
def test_sample_errors_are_one_line(narrow, tmp_path):
    ckpt = narrow / "checkpoints" / "last.ckpt"
    data = ckpt.read_bytes()
    (tmp_path / "half.ckpt").write_bytes(data[: len(data) // 2])
    (tmp_path / "noise.ckpt").write_bytes(os.urandom(4096))
    for name, words in [("missing.ckpt", ["gf sample:", "checkpoint not found", "missing.ckpt"]),
                        ("half.ckpt", ["gf sample:", "half.ckpt is truncated or corrupted", f"({len(data) // 2} bytes"]),
                        ("noise.ckpt", ["gf sample:", "noise.ckpt is truncated or corrupted", "(4096 bytes"])]:
        assert_one_line_error(gf("sample", "--ckpt", tmp_path / name, "--num-samples", 5, cwd=tmp_path), *words)
    # hyper-parameters of one shape, weights of another
    state = torch.load(ckpt, weights_only=True)
    state["hyper_parameters"]["net"]["init_args"]["width"] = 128
    torch.save(state, tmp_path / "mixed.ckpt")
    assert_one_line_error(gf("sample", "--ckpt", tmp_path / "mixed.ckpt", "--num-samples", 5, cwd=tmp_path),
                          "mixed.ckpt is of another model or shape", "checkpoint (64, 64) vs model (128, 128)")
    # a malicious pickle: refused, not run; run (and so trusted) only with --trust-checkpoint
    evil, marker = malicious_checkpoint(tmp_path)
    assert_one_line_error(gf("sample", "--ckpt", evil, cwd=tmp_path), "evil.ckpt holds pickled Python objects",
                          "--trust-checkpoint")
    assert not marker.exists()
    gf("sample", "--ckpt", evil, "--trust-checkpoint", cwd=tmp_path)
    assert marker.is_dir()


@pytest.mark.slow
def test_fit_resume_errors_are_one_line(narrow, tmp_path):
    ckpt = narrow / "checkpoints" / "last.ckpt"
    # another shape: the config's width 128 against the checkpoint's 64 (an explicit file and --ckpt_path last)
    last = assert_one_line_error(gf("fit", "-c", CONFIG, *TINY, "--trainer.max_steps", 40, "--ckpt_path", ckpt,
                                    cwd=tmp_path), "gf fit:", str(ckpt), "of another model or shape",
                                 "checkpoint (64, 64) vs model (128, 128)")
    assert "(GF_DEBUG=1 shows the traceback)" in last
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(ckpt, run / "checkpoints" / "last.ckpt")
    assert_one_line_error(gf("fit", "-c", CONFIG, *TINY, "--trainer.max_steps", 40, "--trainer.default_root_dir", run,
                             "--ckpt_path", "last", cwd=tmp_path), "of another model or shape")
    # a truncated last.ckpt, found by --ckpt_path last (read through AtomicCheckpointIO)
    data = ckpt.read_bytes()
    (run / "checkpoints" / "last.ckpt").write_bytes(data[: len(data) // 3])
    assert_one_line_error(gf("fit", "-c", CONFIG, *TINY, "--trainer.max_steps", 40, "--trainer.default_root_dir", run,
                             "--ckpt_path", "last", "--model.init_args.net.init_args.width", 64, cwd=tmp_path),
                          "last.ckpt is truncated or corrupted", f"({len(data) // 3} bytes")
    assert_one_line_error(gf("fit", "-c", CONFIG, *TINY, "--ckpt_path", tmp_path / "gone.ckpt", cwd=tmp_path),
                          "checkpoint not found", "gone.ckpt")


# ----------------------------------------------------------------------------------------- optimizer spec
@pytest.mark.slow
def test_a_cli_checkpoint_loads_without_the_optimizer_warning_and_keeps_its_optimizer(narrow):
    from gf.module import GuidedFlowModule

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = GuidedFlowModule.load_from_checkpoint(narrow / "checkpoints" / "last.ckpt")
    lost = [str(w.message) for w in caught if "cannot record" in str(w.message) or "cannot be" in str(w.message)]
    assert not lost, lost
    spec = module.hparams["optimizer"]
    assert isinstance(spec, dict) and spec["init_args"]["lr"] == 0.001
    module_name, _, name = spec["class_path"].rpartition(".")
    assert getattr(__import__(module_name, fromlist=[name]), name) is torch.optim.Adam
    opt = module.configure_optimizers()
    assert type(opt) is torch.optim.Adam and opt.param_groups[0]["lr"] == 0.001


def test_trust_flag_does_not_outlive_its_command(monkeypatch, tmp_path):
    from gf.cli import main

    monkeypatch.delenv("GF_TRUST_CHECKPOINT", raising=False)
    with pytest.raises(SystemExit):
        main(["sample", "--ckpt", str(tmp_path / "missing.ckpt"), "--trust-checkpoint"])
    assert "GF_TRUST_CHECKPOINT" not in os.environ  # a later load in this process is not trusted
