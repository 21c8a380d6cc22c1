"""``gf fit`` with DDP on CPU (gloo), the three ways a multi-process run is started: torchrun, plain
environment variables (Lightning's own environment: two simulated nodes on loopback) and SLURM's variables.

Each rank records the batches it trained on and its final weights (``tests/ddp_probe.py``). The toy data set
(64 points, per-device batch 8, 2 ranks) divides evenly, so the distributed sampler pads nothing: within an
epoch the two ranks must see disjoint halves of the data, together all of it, and end with identical weights
(which, from different data, only the gradient all-reduce can give).
"""

import time

import pytest

from datamodules.toy2d import Toy2DMixtureDataModule
from tests.ddp_probe import ROOT, assert_same_weights, clean_env, free_port, gf_command, load_ranks, run_all

CONFIG = ROOT / "configs" / "toy2d.yaml"
NUM_TRAIN, BATCH, WORLD, EPOCHS = 64, 8, 2, 2
STEPS_PER_EPOCH = NUM_TRAIN // (WORLD * BATCH)


def fit_args(run):
    return ["fit", "-c", CONFIG, "--trainer.accelerator", "cpu", "--trainer.strategy", "ddp",
            "--trainer.max_steps", EPOCHS * STEPS_PER_EPOCH, "--trainer.default_root_dir", run,
            "--data.init_args.num_train", NUM_TRAIN, "--data.init_args.num_val", 32,
            "--data.init_args.batch_size", BATCH, "--trainer.callbacks+=ddp_probe.Probe"]


def check_ranks(probe_dir, cluster_environment, node_ranks):
    ranks = load_ranks(probe_dir, WORLD)
    assert [r["cluster_environment"] for r in ranks] == [cluster_environment] * WORLD
    assert [r["rank"] for r in ranks] == [0, 1] and all(r["world_size"] == WORLD for r in ranks)
    assert [r["node_rank"] for r in ranks] == node_ranks
    for r in ranks:
        assert r["steps"] == EPOCHS * STEPS_PER_EPOCH and r["num_training_batches"] == STEPS_PER_EPOCH
        assert [(e, i) for e, i, _ in r["batches"]] == [(e, i) for e in range(EPOCHS) for i in range(STEPS_PER_EPOCH)]
    dm = Toy2DMixtureDataModule(num_train=NUM_TRAIN, num_val=32, batch_size=BATCH)
    dm.setup("fit")
    everything = sorted(map(tuple, dm.train_set.tensors[0].tolist()))
    for epoch in range(EPOCHS):
        seen = [[row for e, _, x in r["batches"] if e == epoch for row in map(tuple, x.tolist())] for r in ranks]
        assert all(len(s) == len(set(s)) == NUM_TRAIN // WORLD for s in seen)
        assert not set(seen[0]) & set(seen[1]), f"epoch {epoch}: the ranks saw common samples"
        assert sorted(seen[0] + seen[1]) == everything  # together: the whole data set, once
    assert_same_weights(ranks)


@pytest.mark.slow
def test_torchrun_two_processes(tmp_path):
    t = time.monotonic()
    port = free_port()
    argv = [*gf_command()[:1], "-m", "torch.distributed.run", "--nproc_per_node", WORLD, "--master_addr",
            "127.0.0.1", "--master_port", port, "-m", "gf.cli", *fit_args(tmp_path / "run"), "--trainer.devices",
            WORLD]
    run_all([(list(map(str, argv)), clean_env(GF_PROBE_DIR=tmp_path / "probe"))], cwd=tmp_path)
    check_ranks(tmp_path / "probe", "TorchElasticEnvironment", node_ranks=[0, 0])
    print(f"torchrun DDP: {time.monotonic() - t:.0f} s")


@pytest.mark.slow
def test_two_simulated_nodes_with_env_vars(tmp_path):
    t = time.monotonic()
    port = free_port()
    args = [*fit_args(tmp_path / "run"), "--trainer.num_nodes", WORLD, "--trainer.devices", 1]
    procs = [(gf_command(*args), clean_env(MASTER_ADDR="127.0.0.1", MASTER_PORT=port, NODE_RANK=node,
                                           WORLD_SIZE=WORLD, LOCAL_RANK=0, GF_PROBE_DIR=tmp_path / "probe"))
             for node in range(WORLD)]
    run_all(procs, cwd=tmp_path)
    check_ranks(tmp_path / "probe", "LightningEnvironment", node_ranks=[0, 1])
    print(f"env-var DDP (2 nodes): {time.monotonic() - t:.0f} s")


def slurm_env(proc_id: int, port: int, **extra) -> dict:
    """What ``srun`` sets for task ``proc_id`` of ``sbatch --nodes 2 --ntasks-per-node 1`` (the variables
    Lightning's ``SLURMEnvironment`` reads); the root node comes from ``SLURM_NODELIST``."""
    return clean_env(SLURM_NTASKS=WORLD, SLURM_NTASKS_PER_NODE=1, SLURM_NNODES=WORLD, SLURM_PROCID=proc_id,
                     SLURM_LOCALID=0, SLURM_NODEID=proc_id, SLURM_JOB_ID=4242, SLURM_JOB_NAME="gf-test",
                     SLURM_NODELIST="127.0.0.1", MASTER_PORT=port, **extra)


@pytest.mark.slow
def test_slurm_two_nodes(tmp_path):
    t = time.monotonic()
    port = free_port()
    args = [*fit_args(tmp_path / "run"), "--trainer.num_nodes", WORLD, "--trainer.devices", 1]
    procs = [(gf_command(*args), slurm_env(r, port, GF_PROBE_DIR=tmp_path / "probe")) for r in range(WORLD)]
    run_all(procs, cwd=tmp_path)
    check_ranks(tmp_path / "probe", "SLURMEnvironment", node_ranks=[0, 1])
    print(f"SLURM DDP (2 nodes): {time.monotonic() - t:.0f} s")


def test_slurm_environment_is_the_one_detected(monkeypatch):
    """The SLURM variables of the test above make Lightning pick its SLURM environment with their ranks (so
    the test exercises SLURM, not the plain environment)."""
    from lightning.fabric.plugins.environments import SLURMEnvironment

    for k, v in slurm_env(1, 12345).items():
        monkeypatch.setenv(k, v)
    assert SLURMEnvironment.detect()
    env = SLURMEnvironment()
    assert (env.global_rank(), env.world_size(), env.local_rank(), env.node_rank()) == (1, 2, 0, 1)
    assert (env.main_address, env.main_port) == ("127.0.0.1", 12345)
    env.validate_settings(num_devices=1, num_nodes=2)
    with pytest.raises(ValueError, match="num_nodes"):
        env.validate_settings(num_devices=1, num_nodes=1)
