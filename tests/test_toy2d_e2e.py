"""The toy 2-D quick start of README.md, for real: train toy2d with the shipped config, sample, evaluate (slow)."""

import json

import pytest

from tests.test_cli import CONFIG, gf


@pytest.mark.slow
def test_toy2d_guidance_moves_samples_away_from_the_mixture(tmp_path):
    gf("fit", "-c", CONFIG, cwd=tmp_path)
    ckpts = tmp_path / "runs" / "toy2d" / "checkpoints"
    gf("sample", "--ckpt", ckpts, "--guidance", "1,2,3,4", "--out", tmp_path / "fig.npz", cwd=tmp_path)
    assert (tmp_path / "fig.png").is_file()
    gf("evaluate", "--task", "toy2d", "--ckpt", ckpts, "--guidance", "0,1,2,4", "--num-samples", 1000,
       "--out", tmp_path / "eval", cwd=tmp_path)
    rows = {r["guidance"]: r for r in json.loads((tmp_path / "eval.json").read_text())}
    # w = 0 samples the unconditional mixture: about 1/K of samples land in "their" component
    assert rows[0.0]["class_agreement"] < 0.5
    # w = 1 samples q(x | y): mostly the right component, mean at mu_y
    assert rows[1.0]["class_agreement"] > 0.9 and rows[1.0]["mean_dist"] < 0.1
    # w > 1 leaves the mixture: agreement rises and the class means move outwards, monotonically in w
    assert rows[2.0]["class_agreement"] > rows[1.0]["class_agreement"]
    assert rows[1.0]["mean_dist"] + 0.1 < rows[2.0]["mean_dist"] < rows[4.0]["mean_dist"]
    # --resume reuses every row of the same weights and settings, computes the new ones, and writes under the run
    # by default (never into the repository's results/)
    gf("evaluate", "--task", "toy2d", "--ckpt", ckpts, "--guidance", "0,1,2,4,3", "--num-samples", 1000,
       "--out", tmp_path / "eval", "--resume", cwd=tmp_path)
    again = json.loads((tmp_path / "eval.json").read_text())
    assert len(again) == 5 and {r["guidance"]: r["class_agreement"] for r in again if r["guidance"] != 3.0} == {
        w: r["class_agreement"] for w, r in rows.items()}
    gf("evaluate", "--task", "toy2d", "--ckpt", ckpts, "--guidance", "1", "--steps", "5", "--solver", "sde",
       "--temperature", "0.5", "--num-samples", 100, cwd=tmp_path)
    (row,) = json.loads((tmp_path / "runs" / "toy2d" / "eval" / "toy2d.json").read_text())
    assert row["solver"] == "sde" and row["temperature"] == 0.5 and row["nfe"] == 5 and row["weights_sha256"]
