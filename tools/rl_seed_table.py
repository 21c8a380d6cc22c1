"""Aggregate `gf evaluate --task rl` tables over training seeds (results/README.md "Offline RL", 3 seeds x 20 episodes).

    python tools/rl_seed_table.py results/rl/hopper_medium_guidance results/rl/hopper_medium_guidance_nu01 \
        --seeds 0 1 2 --out results/rl/hopper_medium_guidance_seeds

Each PREFIX names one table per training seed: ``PREFIX.json`` for seed 0 and ``PREFIX_s{S}.json`` for the others
(what ``tools/rl_results.sh`` writes). Rows are matched on their target return and setting (every spec field but
the seed, from the sampler registry: :func:`gf.evaluation.selection.setting_of`; an option a row's solver does not
read, such as an euler row's temperature, is absent from the row and from its setting). Per setting it reports the mean over seeds of each seed's mean normalized return, the standard
deviation across seeds (training-seed spread), the standard error of that mean (std / sqrt(seeds)), the pooled
episode count, every seed's own mean, and the dataset's average normalized return. A setting missing from one
seed's table is an error that names the file, so a partial table is never averaged silently.
Writes ``OUT.csv`` and ``OUT.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gf.evaluation.selection import mean_se, setting_label, setting_of  # noqa: E402
from gf.evaluation.table import write_table  # noqa: E402

#: the row fields this tool reads besides the setting
NEEDS = ("rtg", "solver", "guidance", "noise_std", "normalized_return_mean", "episodes")


def setting_key(row: dict) -> tuple:
    """``(("rtg", ...), *setting)``: what tells a row's cell apart across the seeds' tables."""
    return (("rtg", row["rtg"]),) + setting_of(row)


def seed_file(prefix: str, seed: int) -> Path:
    return Path(f"{prefix}.json" if seed == 0 else f"{prefix}_s{seed}.json")


def load_rows(path: Path) -> dict[tuple, dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no table for this seed (run SEED=... tools/rl_results.sh seeds first)")
    rows = json.loads(path.read_text())
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise ValueError(f"{path}: expected a JSON list of rows as gf evaluate --task rl writes")
    out = {}
    for r in rows:
        missing = [k for k in NEEDS if k not in r]
        if missing:
            raise KeyError(f"{path}: a row lacks {missing}")
        out[setting_key(r)] = r
    return out


def aggregate(prefix: str, seeds: list[int]) -> list[dict]:
    tables = {s: load_rows(seed_file(prefix, s)) for s in seeds}
    settings = list(tables[seeds[0]])
    for s in seeds[1:]:
        extra = set(tables[s]) - set(settings)
        settings += [k for k in tables[s] if k in extra]
    rows = []
    for key in settings:
        missing = [str(seed_file(prefix, s)) for s in seeds if key not in tables[s]]
        if missing:
            raise KeyError(f"setting {setting_label(key)} is missing from {missing}")
        means = [tables[s][key]["normalized_return_mean"] for s in seeds]
        n = len(means)
        mean, se = mean_se(means)  # over the training seeds; NaN for one seed
        first = tables[seeds[0]][key]
        rows.append({
            "table": Path(prefix).name, **{k: v for k, v in key if v is not None}, "seeds": n,
            "episodes_total": sum(tables[s][key]["episodes"] for s in seeds),
            "normalized_return_mean": mean, "seed_std": se * math.sqrt(n), "seed_se": se,
            "per_seed": " ".join(f"{m:.4f}" for m in means),
            "dataset_normalized_return": first.get("dataset_normalized_return"),
            "ref_scores": first.get("ref_scores"),
        })
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("prefixes", nargs="+", help="table prefixes (PREFIX.json = seed 0, PREFIX_sS.json = seed S)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--out", required=True, help="output prefix: OUT.csv and OUT.json")
    args = p.parse_args(argv)
    try:
        rows = [r for prefix in args.prefixes for r in aggregate(prefix, args.seeds)]
    except (FileNotFoundError, KeyError, ValueError) as e:
        sys.exit(f"rl_seed_table: {e.args[0] if isinstance(e, KeyError) else e}")
    if not rows:
        sys.exit("rl_seed_table: the tables hold no rows")
    write_table(rows, args.out)
    print(f"{'table':32s} {'rtg':>4s} {'w':>4s} {'nu':>4s} {'mean':>7s} {'+-se':>7s} {'std':>7s}  per seed            data")
    for r in rows:
        print(f"{r['table']:32s} {r['rtg']:4.2f} {r['guidance']:4.1f} {r['noise_std']:4.1f} {r['normalized_return_mean']:7.4f} "
              f"{r['seed_se']:7.4f} {r['seed_std']:7.4f}  {r['per_seed']:20s} {r['dataset_normalized_return']:.4f}")
    print(f"{rows[0]['seeds']} training seeds; {rows[0]['episodes_total']} episodes per setting in all; "
          f"normalized with {rows[0]['ref_scores']} reference scores; gymnasium v5 envs")
    return rows


if __name__ == "__main__":
    main()
