"""``ResultTable``: the rows of an evaluation, written after every cell, and ``--resume`` that cannot be stale.

A *cell* is one measurement: a model's weights, a :class:`~gf.evaluation.SampleSpec` and the task's own settings
(episodes, sample count, mode, ...). Its key is a hash of exactly those::

    key = sha256(json({"weights": weights_sha256, "data": data_sha, "spec": spec.fields(), **cell}))

so a row is reused by ``--resume`` only for the same weights (a checkpoint retrained at the same path and step
has a new key) and the same sampling. A reused row says ``"reused": true``.

And only for the same code: every row records ``code_sha`` (:func:`gf.evaluation.provenance.code_sha`, a hash of
the source of ``gf``, ``tasks`` and ``datamodules``; the table adds it to rows that lack it). On ``--resume`` a row
whose key matches but whose ``code_sha`` is not this code's (or that has none: written before code hashes) is
computed again, and the table says once on stderr how many rows of the file came from other code;
``reuse_other_code=True`` (``--reuse-other-code``) reuses them, marked ``"other_code": true``.

Writing: rank 0 holds the rows and writes ``{out}.json`` and ``{out}.csv`` after every cell, each to a temporary
file moved over the old one (``os.replace``), so an interrupted run leaves a complete table. Rows of the earlier
file that this run does not recompute are kept (other cells, or rows written before keys existed), and so are
rows that another process wrote to the same file meanwhile: every read and every read-merge-write of the file holds
an exclusive lock (``fcntl.flock`` of the sidecar ``{out}.json.lock``, removed by its holder after the write), so
two processes that add rows to one ``--out`` at once keep every row of both (the lock is per file, on the same
machine or on a shared file system with POSIX locks; where locks are refused the table warns once and writes
without). JSON rows keep
lists as lists; the CSV writes them as JSON. Under ``torchrun`` rank 0 reads the earlier file and every rank gets
the done keys (:func:`gf.distributed.broadcast_from_rank0`), so all ranks skip the same cells.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from gf.distributed import DistContext, broadcast_from_rank0, current

try:
    import fcntl
except ImportError:  # not POSIX (Windows): one writer per table
    fcntl = None

__all__ = ["ResultTable", "cell_key", "atomic_write_text", "atomic_write_bytes", "plain", "write_table", "format_table",
           "identity_fields", "row_identity", "ddim_convention", "series_key", "series_label"]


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


_LOCK_WARNED: set[str] = set()


@contextlib.contextmanager
def file_lock(path: str | Path):
    """Hold an exclusive ``fcntl.flock`` of the lock file ``path`` (created, and removed again before release).

    A waiter that gets the lock of a file its holder removed meanwhile takes the new file's lock instead (it checks
    that ``path`` is still the file it locked), so removing it is safe. Not re-entrant: a second ``file_lock`` of the
    same path in the same process waits forever. Where ``fcntl`` is missing or the file system refuses locks it
    warns once per path and runs unlocked."""
    path = Path(path)
    if fcntl is None:
        yield
        return
    with contextlib.suppress(OSError):
        path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:  # e.g. a read-only folder (a table only read)
            fd, refused = None, e
        else:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                refused = None
            except OSError as e:  # e.g. a file system without locks
                os.close(fd)
                refused = e
                with contextlib.suppress(OSError):
                    os.unlink(path)
        if refused is not None:
            if str(path) not in _LOCK_WARNED:
                _LOCK_WARNED.add(str(path))
                warnings.warn(f"{path}: cannot lock ({refused}); writing without a lock (two processes writing this "
                              "table at once may lose rows)", RuntimeWarning, stacklevel=3)
            yield
            return
        try:
            held = os.fstat(fd)
            now = os.stat(path)
            same = (held.st_dev, held.st_ino) == (now.st_dev, now.st_ino)
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # its holder removed it while this process waited: lock the new one
    try:
        yield
    finally:
        try:
            os.unlink(path)
        except OSError:
            pass
        os.close(fd)


def _content(row: Any) -> str:
    return json.dumps(row, sort_keys=True, default=str)


def _identity(row: Any) -> tuple[str, str]:
    """Rows with a ``cell_key`` are one row per key (a newer row of the key replaces the older); others are their
    content."""
    if isinstance(row, dict) and row.get("cell_key"):
        return ("key", str(row["cell_key"]))
    return ("row", _content(row))


class ResultTable:
    """The rows of one evaluation at ``out`` (``{out}.json``, ``{out}.csv``); see the module docstring.

    ``resume``: reuse the rows of an earlier ``{out}.json`` whose key matches (:meth:`lookup`) and whose
    ``code_sha`` is this code's; ``reuse_other_code``: also those of other code (marked ``"other_code": true``).
    Without ``resume`` the earlier file's rows are still kept in the written table unless ``keep_previous=False``,
    but never reused. Rows that other processes add to the file while this table lives are kept either way.
    """

    def __init__(self, out: str | Path, resume: bool = False, ctx: DistContext | None = None,
                 keep_previous: bool = True, reuse_other_code: bool = False) -> None:
        from gf.evaluation.provenance import code_sha

        self.out = Path(out)
        self.ctx = ctx if ctx is not None else current()
        self.json_path = self.out.with_name(self.out.name + ".json")
        self.csv_path = self.out.with_name(self.out.name + ".csv")
        self.lock_path = self.out.with_name(self.out.name + ".json.lock")
        self.code_sha = code_sha()
        self.reuse_other_code = bool(reuse_other_code)
        previous: list = []
        if self.ctx.is_main:
            with file_lock(self.lock_path):
                previous = self._read()
        done: dict[str, dict] = {}
        if resume:
            other: dict[str, int] = {}
            for r in previous:
                if not (isinstance(r, dict) and r.get("cell_key")):
                    continue
                if r.get("code_sha") != self.code_sha:
                    sha = str(r.get("code_sha") or "none")
                    other[sha] = other.get(sha, 0) + 1
                    if not self.reuse_other_code:
                        continue
                    r = {**r, "other_code": True}
                done[r["cell_key"]] = r
            if other:
                shas = ", ".join(f"{sha} ({n})" for sha, n in sorted(other.items()))
                action = ("reusing them as --reuse-other-code asks (marked other_code)" if self.reuse_other_code
                          else "recomputing; --reuse-other-code keeps them")
                print(f"{sum(other.values())} rows of {self.json_path} came from other code (code_sha {shas}; this "
                      f"code {self.code_sha}); {action}", file=sys.stderr, flush=True)
        self._done_keys: set[str] = broadcast_from_rank0(set(done), self.ctx)
        self._done = done
        self._previous = previous if keep_previous else []
        # without keep_previous the rows of the file at the start are dropped, but not those other processes add later
        self._stale = set() if keep_previous else {_content(r) for r in previous}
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
        if stored.get("guide") and "guide_checkpoint" not in stored:  # which file the guide's weights hash came from
            from gf.evaluation.guides import guide_checkpoint

            stored["guide_checkpoint"] = guide_checkpoint(stored["guide"])
        if key is not None:
            stored["cell_key"] = key
        stored.setdefault("reused", False)
        stored.setdefault("code_sha", self.code_sha)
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
        with file_lock(self.lock_path):  # read, merge and write as one step: no other writer's row is lost
            self._merge(self._read())
            rows = self.all_rows()
            if not rows:
                return
            atomic_write_text(self.json_path, json.dumps(rows, indent=2, default=str) + "\n")
            atomic_write_text(self.csv_path, _csv_text(rows))

    def _merge(self, current: Sequence[Any]) -> None:
        """Take into the kept rows those of ``current`` (the file now) that other processes wrote: rows of keys this
        run did not compute (the file's version replaces an older one of the same key) and rows without keys."""
        mine_keys = {r.get("cell_key") for r in self.rows if r.get("cell_key")}
        mine = {_content({**r, "reused": False}) for r in self.rows}
        index = {_identity(r): i for i, r in enumerate(self._previous)}
        for r in current:
            if isinstance(r, dict) and r.get("cell_key") in mine_keys:
                continue
            content = _content(r)
            if content in mine or content in self._stale:
                continue
            ident = _identity(r)
            if ident in index:
                self._previous[index[ident]] = r
            else:
                index[ident] = len(self._previous)
                self._previous.append(r)


# --- tables outside a ResultTable (benchmarks, tools) ----------------------------------------------------------------

def write_table(rows: Sequence[Mapping[str, Any]], prefix: str | Path) -> tuple[Path, Path]:
    """Write ``rows`` to ``{prefix}.csv`` and ``{prefix}.json`` (each atomically, as :class:`ResultTable` does);
    returns both paths."""
    if not rows:
        raise ValueError(f"no rows to write to {prefix}")
    prefix = Path(prefix)
    csv_path, json_path = prefix.with_name(prefix.name + ".csv"), prefix.with_name(prefix.name + ".json")
    rows = [plain(dict(r)) for r in rows]
    atomic_write_text(csv_path, _csv_text(rows))
    atomic_write_text(json_path, json.dumps(rows, indent=2, default=str))
    return csv_path, json_path


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None,
                 floatfmt: str = ".4g") -> str:
    """An aligned plain-text table of ``rows`` (``columns`` picks and orders them)."""
    columns = list(columns or dict.fromkeys(k for r in rows for k in r))

    def cell(v: Any) -> str:
        return format(v, floatfmt) if isinstance(v, float) else ("-" if v is None else str(v))

    cells = [[cell(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def ddim_convention(row: Mapping[str, Any]) -> str | None:
    """The DDIM convention that made a result row's samples (``ddim_eps``: ``raw`` or ``from_x1``) for a ``ddim``
    row, else ``None``: the two conventions sample differently, so tables and plots keep them apart."""
    return row.get("ddim_eps") if row.get("solver") == "ddim" else None


#: the fields of a row that say which weights and which evaluation made it (beyond the spec's fields)
_RUN_IDENTITY = ("weights_sha256", "checkpoint", "step", "method", "num_samples", "reference")


def identity_fields() -> tuple[str, ...]:
    """The fields that make a row's samples: which weights and evaluation (``weights_sha256``, ``checkpoint``, ...)
    and every field of :class:`gf.sampling.SampleSpec` (from the sampler registry, so a new sampler option is in
    it). Rows that agree on all of them but the seed are repeats of one cell (the spread of its sampling noise)."""
    from gf.sampling import spec_field_names

    return _RUN_IDENTITY + tuple(spec_field_names())


def row_identity(row: Mapping[str, Any], ignore: Sequence[str] = ()) -> tuple:
    """The values of :func:`identity_fields` in ``row`` (each option's row default where absent, so a row written
    before an option existed matches one that has its default), without the ``ignore`` d ones."""
    from gf.sampling import row_value

    return tuple(str(row_value(row, k)) for k in identity_fields() if k not in ignore)


#: the fields of a row besides the spec's that say which model a plotted series is of (its method and training step)
_SERIES_RUN = ("method", "step")
_SERIES_SHORT = {"guidance": "w"}


def _hashable(value: Any) -> Any:
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


def series_key(row: Mapping[str, Any], exclude: Sequence[str] = ("guidance", "steps", "seed")) -> tuple:
    """The series (a curve, a panel) a result row belongs to: ``((field, value), ...)`` over its ``method``,
    training ``step``, the spec's common fields (:data:`gf.sampling.COMMON_FIELDS`: solver, precision, noise std,
    ...) and every option its solver reads (from the sampler registry: a new option is a field of the key), less
    ``exclude`` (by default what a plot puts on its axes or over lines: guidance, steps, seed). Values are
    :func:`gf.sampling.row_value` (an option left out of rows at its default has it: ``time_grid`` ``uniform``), so
    rows written before an option existed join the curve of its default. A row of a sampler this code does not know
    keys on the common fields only. Hashable."""
    from gf.sampling import COMMON_FIELDS, reads, row_value

    try:
        read = reads(row.get("solver"))
    except ValueError:
        read = ()
    fields = [f for f in dict.fromkeys((*_SERIES_RUN, *COMMON_FIELDS, *read)) if f not in exclude]
    return tuple((f, _hashable(row_value(dict(row), f))) for f in fields)


def series_label(key: Sequence[tuple[str, Any]], among: Iterable[Sequence[tuple[str, Any]]] | None = None) -> str:
    """A :func:`series_key` as text: ``DDPM (ddim, clip 1.0, raw) step 6000``. The solver's options: by their short
    name (``T``, ``clip``, ``w(t)``, ``grid``), a choice without one by its value, any other only where it is not its
    default; an option without a value (a nullable one at ``None``: no clipping) and one left out of rows at its
    default (the uniform grid) are not shown. The other fields (precision, noise std, guidance, ...) are shown only
    where their value differs between the keys of ``among`` (the series plotted together), so a label says what
    tells its curve apart without repeating what all share."""
    from gf.sampling import all_options

    declared = all_options()
    values = dict(key)
    others = [dict(k) for k in (among or ())]
    parts = [str(values["solver"])] if values.get("solver") is not None else []
    rest = []
    for name, value in key:
        if name in _SERIES_RUN or name == "solver":
            continue
        opt = declared.get(name)
        if opt is None:  # a common field: where it tells the series apart
            if len({str(o.get(name)) for o in others} | {str(value)}) > 1:
                rest.append(f"{_SERIES_SHORT.get(name, name)} {value}")
        elif value is None or (opt.omit_default and value == opt.default):
            continue
        elif opt.short is not None:
            parts.append(f"{opt.short} {value}")
        elif opt.choices is not None:
            parts.append(str(value))
        elif value != opt.default:
            parts.append(f"{name} {value}")
    inner = ", ".join(parts + rest)
    method = values.get("method")
    text = f"{method} ({inner})" if method is not None and inner else str(method) if method is not None else inner
    return text + (f" step {values['step']}" if values.get("step") is not None else "")
