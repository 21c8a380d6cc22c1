"""Result tables: rows of dicts written as CSV and JSON side by side, and printed aligned."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Sequence


def ddim_convention(row: dict[str, Any]) -> str | None:
    """The DDIM convention that made a result row's samples (``ddim_eps``: ``raw`` or ``from_x1``) for a ``ddim``
    row, else ``None``: the two conventions sample differently, so tables and plots keep them apart."""
    return row.get("ddim_eps") if row.get("solver") == "ddim" else None


#: the fields that make a row's samples (what a sweep varies and what its weights are): rows that agree on all of
#: them but the seed are repeats of one cell (the spread of its sampling noise)
IDENTITY_FIELDS = ("weights_sha256", "checkpoint", "step", "method", "num_samples", "reference", "solver", "steps",
                   "guidance", "seed", "precision", "noise_std", "temperature", "clip_x1", "ddim_eps", "sde_diffusion",
                   "sde_norm", "sde_last_step", "atol", "rtol")


def row_identity(row: dict[str, Any], ignore: Sequence[str] = ()) -> tuple:
    """The values of :data:`IDENTITY_FIELDS` in ``row`` (``None`` where absent), without the ``ignore`` d ones."""
    return tuple(str(row.get(k)) for k in IDENTITY_FIELDS if k not in ignore)


def write_table(rows: Sequence[dict[str, Any]], prefix: str | Path) -> tuple[Path, Path]:
    """Write ``rows`` to ``{prefix}.csv`` and ``{prefix}.json``; returns both paths."""
    if not rows:
        raise ValueError(f"no rows to write to {prefix}")
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    fields = list(dict.fromkeys(k for r in rows for k in r))
    csv_path, json_path = prefix.with_name(prefix.name + ".csv"), prefix.with_name(prefix.name + ".json")
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    json_path.write_text(json.dumps(list(rows), indent=2, default=str))
    return csv_path, json_path


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None, floatfmt: str = ".4g") -> str:
    """An aligned plain-text table of ``rows`` (``columns`` picks and orders them)."""
    columns = list(columns or dict.fromkeys(k for r in rows for k in r))

    def cell(v: Any) -> str:
        return format(v, floatfmt) if isinstance(v, float) else ("-" if v is None else str(v))

    cells = [[cell(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)
