"""``ResultTable``: the rows of an evaluation, written after every cell, and ``--resume`` that cannot be stale.

A *cell* is one measurement: a model's weights, a :class:`~gf.evaluation.SampleSpec` and the task's own settings
(episodes, sample count, mode, ...). Its key is a hash of exactly those::

    key = sha256(json({"weights": weights_sha256, "data": data_sha, "spec": spec.fields(), **cell}))

so a row is reused by ``--resume`` only for the same weights (a checkpoint retrained at the same path and step
has a new key) and the same sampling. A reused row says ``"reused": true``.

Writing: rank 0 holds the rows and writes ``{out}.json`` and ``{out}.csv`` after every cell, each to a temporary
file moved over the old one (``os.replace``), so an interrupted run leaves a complete table. Rows of the earlier
file that this run does not recompute are kept (other cells, or rows written before keys existed), and so are
rows that another process wrote to the same file meanwhile: the file is read again before every write. JSON rows keep
lists as lists; the CSV writes them as JSON. Under ``torchrun`` rank 0 reads the earlier file and every rank gets
the done keys (:func:`gf.distributed.broadcast_from_rank0`), so all ranks skip the same cells.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from gf.distributed import DistContext, broadcast_from_rank0, current

__all__ = ["ResultTable", "cell_key", "atomic_write_text", "atomic_write_bytes", "plain"]


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays, tensors and tuples as plain Python (lists stay lists)."""
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "tolist") and callable(value.tolist):  # numpy arrays and scalars, torch tensors
        return plain(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return value  # json writes NaN, as the tables always have
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def cell_key(weights_sha256: str | None, data_sha: str | None, spec_fields: Mapping[str, Any] | None,
             cell: Mapping[str, Any]) -> str:
    """The key of a cell (module docstring): a hex SHA-256."""
    payload = {"weights": weights_sha256, "data": data_sha, "spec": plain(dict(spec_fields or {})), **plain(dict(cell))}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``: a reader (or a
    run killed mid-write) sees the old file or the new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # as open() would have made it (mkstemp makes it owner-only)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | Path, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` (UTF-8)."""
    atomic_write_bytes(path, text.encode())


def _csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    fields = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in r.items()})
    return buf.getvalue()


class ResultTable:
    """The rows of one evaluation at ``out`` (``{out}.json``, ``{out}.csv``); see the module docstring.

    ``resume``: reuse the rows of an earlier ``{out}.json`` whose key matches (:meth:`lookup`). Without it the
    earlier file's rows are still kept in the written table unless ``keep_previous=False``, but never reused.
    """

    def __init__(self, out: str | Path, resume: bool = False, ctx: DistContext | None = None,
                 keep_previous: bool = True) -> None:
        self.out = Path(out)
        self.ctx = ctx if ctx is not None else current()
        self.json_path = self.out.with_name(self.out.name + ".json")
        self.csv_path = self.out.with_name(self.out.name + ".csv")
        previous = self._read() if self.ctx.is_main and (resume or keep_previous) else []
        done = {r["cell_key"]: r for r in previous if isinstance(r, dict) and r.get("cell_key")} if resume else {}
        self._done_keys: set[str] = broadcast_from_rank0(set(done), self.ctx)
        self._done = done
        self._previous = previous if keep_previous else []
        self._keep_previous = keep_previous
        self.rows: list[dict] = []  # this run's rows (computed or reused), in order

    def _read(self) -> list[dict]:
        """The rows of ``{out}.json`` now ([] when there is none), or a ``ValueError`` naming the file."""
        if not self.json_path.is_file():
            return []
        try:
            rows = json.loads(self.json_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{self.json_path}: not a JSON result table ({e}); move it away or pick another "
                             "--out") from None
        if not isinstance(rows, list):
            raise ValueError(f"{self.json_path}: expected a JSON list of rows, got {type(rows).__name__}")
        return rows

    # --- keys ---------------------------------------------------------------------------------------------------
    @staticmethod
    def key(provenance: Mapping[str, Any], spec=None, **cell: Any) -> str:
        """The cell key of rows from ``provenance`` (:func:`gf.evaluation.provenance`), ``spec`` and ``cell``."""
        fields = spec.fields() if hasattr(spec, "fields") else spec
        return cell_key(provenance.get("weights_sha256"), provenance.get("data_sha"), fields, cell)

    def done(self, key: str) -> bool:
        """Whether an earlier run computed the cell ``key`` (known on every rank)."""
        return key in self._done_keys

    def lookup(self, key: str, need: Iterable[str] = ()) -> dict | None:
        """The earlier row of ``key`` marked ``"reused": true`` if it holds every column of ``need``, else ``None``.

        On ranks other than 0 it returns ``{}`` for a done key (they hold no rows; the key says the cell is done)."""
        if key not in self._done_keys:
            return None
        if not self.ctx.is_main:
            return {}
        row = self._done[key]
        if not all(c in row for c in need):
            return None
        return {**row, "reused": True}

    def lookup_all(self, keys: Sequence[str], need: Iterable[str] = (), accept=None) -> list[dict] | None:
        """Earlier rows of every key of ``keys`` (a cell's rows, e.g. one per guidance weight), or ``None`` when
        any is missing or ``accept(row)`` (judged on rank 0) refuses one; the decision is the same on every rank."""
        need = list(need)
        if not all(k in self._done_keys for k in keys):
            return None
        rows = [self.lookup(k, need) for k in keys]
        missing = any(r is None for r in rows)
        if self.ctx.is_main and not missing and accept is not None:
            missing = not all(accept(r) for r in rows)
        missing = broadcast_from_rank0(missing, self.ctx)
        return None if missing else rows

    # --- rows ---------------------------------------------------------------------------------------------------
    def add(self, row: Mapping[str, Any], key: str | None = None, write: bool = True) -> dict:
        """Append ``row`` (with its ``cell_key``) and, on rank 0, write the table. Returns the stored row."""
        stored = plain(dict(row))
        if key is not None:
            stored["cell_key"] = key
        stored.setdefault("reused", False)
        self.rows.append(stored)
        if write:
            self.write()
        return stored

    def add_reused(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Append rows that :meth:`lookup` returned (nothing is written: the table already holds them)."""
        if self.ctx.is_main:
            self.rows.extend(dict(r) for r in rows)

    def all_rows(self) -> list[dict]:
        """The earlier file's rows that this run did not produce, then this run's rows."""
        mine = {r.get("cell_key") for r in self.rows if r.get("cell_key")}
        kept = [r for r in self._previous if not (isinstance(r, dict) and r.get("cell_key") in mine)]
        own = [{**r, "reused": False} for r in self.rows]  # the file holds each row as it was computed
        return kept + own

    def write(self) -> None:
        """Write ``{out}.json`` and ``{out}.csv`` atomically (rank 0 only; nothing when there are no rows)."""
        if not self.ctx.is_main:
            return
        if self._keep_previous:  # rows another process wrote to the same table since this one started stay
            known = {r.get("cell_key") for r in self._previous + self.rows if isinstance(r, dict)}
            self._previous += [r for r in self._read() if isinstance(r, dict) and r.get("cell_key")
                               and r["cell_key"] not in known]
        rows = self.all_rows()
        if not rows:
            return
        atomic_write_text(self.json_path, json.dumps(rows, indent=2, default=str) + "\n")
        atomic_write_text(self.csv_path, _csv_text(rows))
