"""Read Praat TextGrid files in the long and the short text format (as Montreal Forced Aligner writes them).

Both formats carry the same sequence of values; the long one labels them (``xmin = 0.5``, ``intervals [3]:``),
the short one writes one value a line. Like Praat, the reader tokenizes the file into numbers, double-quoted
strings (``""`` is an escaped quote; a string may span lines) and ``<exists>`` / ``<absent>`` flags, and
skips labels, ``[index]`` headers and ``!`` comments; in the long format each value's label is checked against
the field it should be, so a missing line is reported where it happens. The value sequence is

    "ooTextFile" "TextGrid" xmin xmax <exists> num_tiers
    per tier: "IntervalTier" name xmin xmax n (xmin xmax text) * n     |   "TextTier" name xmin xmax n (time mark) * n

Checks (errors are ``ValueError("<file> line <n>: ...")``): an interval has ``xmin < xmax``; intervals are
contiguous (each starts where the previous one ends, within ``TOLERANCE`` seconds); the first starts at the
tier's xmin and the last ends at the tier's xmax; a tier lies within the TextGrid's ``[xmin, xmax]``; tier
names are unique. UTF-8 (with or without BOM) and UTF-16 (with BOM, as Praat writes non-ASCII files) are read.

The result maps each interval tier's name to its ``(text, start, end)`` intervals, texts stripped of outer
whitespace and otherwise as written (an empty text stays ``""``: mapping silences is the caller's business).
Point tiers (``TextTier``) are parsed and checked but left out, since their marks have no extent.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

#: Seconds of slack in the contiguity and extent checks (MFA writes times with 3-4 decimals).
TOLERANCE = 1e-4

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_LABEL = re.compile(r"[A-Za-z_][A-Za-z_0-9]*")


@dataclass
class _Token:
    value: object  # float, str or bool (for <exists> / <absent>)
    kind: str  # "number", "string", "flag"
    line: int
    label: str | None  # the long format's field name before "=", else None


def _decode(path: str) -> str:
    with open(path, "rb") as f:
        raw = f.read()
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        return raw.decode("utf-16")
    if raw.startswith(b"ooBinaryFile"):
        raise ValueError(f"{path} line 1: a binary TextGrid; save it as a text file (long or short)")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ValueError(f"{path} line {line}: not UTF-8 or UTF-16 text ({e.reason})") from e


def _tokenize(path: str, text: str) -> list[_Token]:
    tokens: list[_Token] = []
    i, n, line = 0, len(text), 1
    label: str | None = None  # the last identifier seen on this line (a long-format field name)
    while i < n:
        c = text[i]
        if c == "\n":
            line, label, i = line + 1, None, i + 1
        elif c.isspace() or c in "=:?":
            i += 1
        elif c == "!":  # comment to the end of the line
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif c == "[":
            j = text.find("]", i)
            if j < 0 or "\n" in text[i:j]:
                raise ValueError(f"{path} line {line}: '[' without a closing ']' on the same line")
            i = j + 1
        elif c == '"':
            start_line, j, parts = line, i + 1, []
            while True:
                k = text.find('"', j)
                if k < 0:
                    raise ValueError(f"{path} line {start_line}: a string that is never closed (missing '\"')")
                parts.append(text[j:k])
                if k + 1 < n and text[k + 1] == '"':  # "" is an escaped quote
                    parts.append('"')
                    j = k + 2
                    continue
                break
            s = "".join(parts)
            line += s.count("\n")
            tokens.append(_Token(s, "string", start_line, label))
            i = k + 1
        elif c == "<":
            j = text.find(">", i)
            word = text[i + 1: j] if j > 0 else ""
            if word not in ("exists", "absent"):
                raise ValueError(f"{path} line {line}: expected <exists> or <absent>, got {text[i:j + 1 or n]!r}")
            tokens.append(_Token(word == "exists", "flag", line, label))
            i = j + 1
        else:
            m = _NUMBER.match(text, i)
            if m and (c.isdigit() or c in "+-."):
                tokens.append(_Token(float(m.group()), "number", line, label))
                i = m.end()
                continue
            m = _LABEL.match(text, i)
            if not m:
                raise ValueError(f"{path} line {line}: unexpected character {c!r}")
            label = m.group()
            i = m.end()
    return tokens


class _Reader:
    def __init__(self, path: str, tokens: list[_Token]) -> None:
        self.path, self.tokens, self.pos = path, tokens, 0
        self.long = any(t.label is not None for t in tokens[2:8])  # the header values carry labels

    def line(self) -> int:
        if self.pos < len(self.tokens):
            return self.tokens[self.pos].line
        return self.tokens[-1].line if self.tokens else 1

    def fail(self, msg: str, line: int | None = None) -> ValueError:
        return ValueError(f"{self.path} line {self.line() if line is None else line}: {msg}")

    def next(self, kind: str, field: str, labels: tuple[str, ...] = ()) -> _Token:
        if self.pos >= len(self.tokens):
            raise self.fail(f"the file ends where {field} was expected")
        t = self.tokens[self.pos]
        if t.kind != kind:
            raise self.fail(f"expected {field} (a {kind}), got {t.kind} {t.value!r}")
        if self.long and labels and t.label is not None and t.label not in labels:
            raise self.fail(f"expected {field} ({' or '.join(labels)} = ...), got {t.label} = {t.value!r}")
        self.pos += 1
        return t

    def number(self, field: str, *labels: str) -> tuple[float, int]:
        t = self.next("number", field, labels)
        return float(t.value), t.line

    def count(self, field: str, *labels: str) -> int:
        v, line = self.number(field, *labels)
        if v < 0 or not float(v).is_integer():
            raise self.fail(f"{field} must be a non-negative integer, got {v}", line)
        return int(v)

    def string(self, field: str, *labels: str) -> str:
        return str(self.next("string", field, labels).value)


def read_textgrid(path: str | os.PathLike) -> dict[str, list[tuple[str, float, float]]]:
    """Interval tiers of a TextGrid: ``{tier name: [(text, start_s, end_s), ...]}`` (see the module docstring)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such TextGrid file")
    r = _Reader(path, _tokenize(path, _decode(path)))
    if r.string("the file type", "type") != "ooTextFile":
        raise r.fail('not a Praat text file (the first line should be File type = "ooTextFile")', 1)
    if r.string("the object class", "class") != "TextGrid":
        raise r.fail('not a TextGrid (Object class should be "TextGrid")', r.tokens[1].line)
    gmin, _ = r.number("the TextGrid's xmin", "xmin")
    gmax, gline = r.number("the TextGrid's xmax", "xmax")
    if not gmax > gmin:
        raise r.fail(f"the TextGrid's xmax ({gmax}) must be greater than its xmin ({gmin})", gline)
    exists = r.next("flag", "<exists> or <absent> (tiers)", ("tiers",)).value
    num_tiers = r.count("the number of tiers", "size") if exists else 0
    tiers: dict[str, list[tuple[str, float, float]]] = {}
    seen: set[str] = set()
    for k in range(1, num_tiers + 1):
        cls_line = r.line()
        cls = r.string(f"the class of tier {k}", "class")
        name = r.string(f"the name of tier {k}", "name")
        if name in seen:
            raise r.fail(f"tier {k} is named {name!r} like an earlier tier (tier names must be unique)", cls_line)
        seen.add(name)
        tmin, tline = r.number(f"tier {name!r}'s xmin", "xmin")
        tmax, tline2 = r.number(f"tier {name!r}'s xmax", "xmax")
        if tmin < gmin - TOLERANCE:
            raise r.fail(f"tier {name!r} starts at {tmin}, before the TextGrid's xmin {gmin}", tline)
        if tmax > gmax + TOLERANCE:
            raise r.fail(f"tier {name!r} ends at {tmax}, beyond the TextGrid's xmax {gmax}", tline2)
        if cls == "IntervalTier":
            tiers[name] = _intervals(r, name, tmin, tmax)
        elif cls == "TextTier":
            _points(r, name, tmin, tmax)
        else:
            raise r.fail(f"tier {k} has class {cls!r}; expected \"IntervalTier\" or \"TextTier\"", cls_line)
    if r.pos < len(r.tokens):
        raise r.fail(f"unexpected values after the {num_tiers} tier(s) the header announces")
    return tiers


def _intervals(r: _Reader, name: str, tmin: float, tmax: float) -> list[tuple[str, float, float]]:
    n = r.count(f"the number of intervals of tier {name!r}", "size", "intervals")
    out: list[tuple[str, float, float]] = []
    prev_end = tmin
    for j in range(1, n + 1):
        start, sline = r.number(f"the xmin of interval {j} of tier {name!r}", "xmin")
        end, eline = r.number(f"the xmax of interval {j} of tier {name!r}", "xmax")
        text = r.string(f"the text of interval {j} of tier {name!r}", "text")
        if not end > start:
            raise r.fail(f"interval {j} of tier {name!r} ends at {end}, not after its start {start}", eline)
        if abs(start - prev_end) > TOLERANCE:
            what = "the tier's xmin" if j == 1 else f"the end of interval {j - 1}"
            kind = "a gap" if start > prev_end else "an overlap"
            raise r.fail(f"interval {j} of tier {name!r} starts at {start} but {what} is {prev_end} ({kind}; "
                         "intervals must be contiguous)", sline)
        if end > tmax + TOLERANCE:
            raise r.fail(f"interval {j} of tier {name!r} ends at {end}, beyond the tier's xmax {tmax}", eline)
        out.append((text.strip(), start, end))
        prev_end = end
    if n and abs(prev_end - tmax) > TOLERANCE:
        raise r.fail(f"the last interval of tier {name!r} ends at {prev_end} but the tier's xmax is {tmax}")
    return out


def _points(r: _Reader, name: str, tmin: float, tmax: float) -> None:
    n = r.count(f"the number of points of tier {name!r}", "size", "points")
    prev = -float("inf")
    for j in range(1, n + 1):
        t, line = r.number(f"the time of point {j} of tier {name!r}", "number", "time")
        r.string(f"the mark of point {j} of tier {name!r}", "mark")
        if not tmin - TOLERANCE <= t <= tmax + TOLERANCE:
            raise r.fail(f"point {j} of tier {name!r} at {t} is outside the tier's [{tmin}, {tmax}]", line)
        if t < prev:
            raise r.fail(f"point {j} of tier {name!r} at {t} comes before the previous point at {prev}", line)
        prev = t
