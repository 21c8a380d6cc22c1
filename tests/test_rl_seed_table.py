"""tools/rl_seed_table.py: a setting's mean +- s.e. over training seeds, rows keyed on the registry's setting."""

import json

import pytest

from tests.tool_modules import load_tool


def _row(solver, ret, temperature=None, **extra):
    row = {"rtg": 0.8, "guidance": 1.5, "solver": solver, "steps": 10, "seed": 0, "precision": "32",
           "noise_std": 1.0, "normalized_return_mean": ret, "episodes": 20, "dataset_normalized_return": 0.5,
           "ref_scores": "d4rl", **extra}
    return row if temperature is None else {**row, "temperature": temperature}  # as gf evaluate writes them


def test_seed_table_keys_on_the_setting_and_writes_mean_se(tmp_path, capsys):
    tool = load_tool("rl_seed_table")
    for seed, (eu, an, grid) in enumerate(((0.2, 0.5, 0.9), (0.4, 0.7, 0.1))):
        rows = [_row("euler", eu), _row("ancestral", an, temperature=0.5),
                _row("ancestral", grid, temperature=0.5, time_grid="snr-cosine:200")]
        (tmp_path / ("t.json" if seed == 0 else f"t_s{seed}.json")).write_text(json.dumps(rows))
    rows = tool.main([str(tmp_path / "t"), "--seeds", "0", "1", "--out", str(tmp_path / "out")])
    assert len(rows) == 3  # the other time grid is its own setting
    euler, anc = rows[0], rows[1]
    assert "temperature" not in euler and anc["temperature"] == 0.5 and anc["time_grid"] == "uniform"
    # mean (0.2 + 0.4) / 2, std sqrt(0.02), s.e. std / sqrt(2) = 0.1
    assert euler["normalized_return_mean"] == pytest.approx(0.3) and euler["seed_se"] == pytest.approx(0.1)
    assert euler["seed_std"] == pytest.approx(0.1 * 2 ** 0.5) and euler["per_seed"] == "0.2000 0.4000"
    assert json.loads((tmp_path / "out.json").read_text())[2]["time_grid"] == "snr-cosine:200"
    assert (tmp_path / "out.csv").read_text().startswith("table,rtg,solver,")
    (tmp_path / "t_s1.json").write_text(json.dumps([_row("euler", 0.4)]))
    with pytest.raises(SystemExit, match="solver=ancestral .* is missing from"):
        tool.main([str(tmp_path / "t"), "--seeds", "0", "1", "--out", str(tmp_path / "out")])
