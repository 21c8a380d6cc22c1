"""Error vs NFE of every solver on Gaussian data, where the exact marginal field and answer are known.

    python bench/solver_accuracy.py [--schedulers ot,cosine,vp]

For N(mu, Sigma) data the flow map is linear, so integrating the exact field from fixed noise has an
exact end point; the table reports the max abs error of each solver against a dopri5 run at
tolerance 1e-10 (in float64), with the NFE each solver reported. Writes bench/results/solver_accuracy.{csv,json}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gf.paths import CondOTScheduler, CosineScheduler, VPScheduler  # noqa: E402
from gf.evaluation.table import format_table, write_table  # noqa: E402
from gf.sampling.ode import FIXED_STEP_SOLVERS, odeint  # noqa: E402
from tests.gaussian import GaussianOracle, reference_gaussian, start_noise  # noqa: E402

SCHEDULERS = {"ot": CondOTScheduler, "cosine": CosineScheduler, "vp": VPScheduler}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--schedulers", default="ot,cosine,vp")
    p.add_argument("--steps", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    p.add_argument("--out", default="bench/results/solver_accuracy")
    a = p.parse_args()
    mu, sigma = reference_gaussian(d=4)
    rows = []
    for name in a.schedulers.split(","):
        sched = SCHEDULERS[name]()
        oracle = GaussianOracle(sched, mu, sigma)
        f = oracle  # called as f(t, x)
        x0 = start_noise(sched, mu, sigma, 512)
        ref = odeint(f, x0, method="dopri5", atol=1e-10, rtol=1e-10).x
        for method in FIXED_STEP_SOLVERS:
            for steps in a.steps:
                sol = odeint(f, x0, method=method, steps=steps)
                rows.append({"scheduler": name, "method": method, "steps": steps, "nfe": sol.nfe,
                             "max_abs_err": float((sol.x - ref).abs().max())})
        for tol in (1e-3, 1e-5):
            sol = odeint(f, x0, method="dopri5", atol=tol, rtol=tol)
            rows.append({"scheduler": name, "method": f"dopri5(tol={tol:g})", "steps": None, "nfe": sol.nfe,
                         "max_abs_err": float((sol.x - ref).abs().max())})
    print(format_table(rows, floatfmt=".3e"))
    write_table(rows, a.out)


if __name__ == "__main__":
    main()
