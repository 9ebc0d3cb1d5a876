"""Radar pulse time files (ICD section 4).

A UTF-8 CSV file with a header line. Column ``time`` (GPS seconds since the start of the
flight's GPS week) is required; an optional integer column ``index`` numbers the pulses
(default: the row number from 0). Other columns are ignored. One row per transmitted
pulse, in strictly increasing time order.

Reading has two paths. The fast path parses the whole file with `numpy.loadtxt` (C
parser, correctly rounded float64) and checks the result with array operations. When
anything is wrong, the slow path re-reads the file line by line with the `csv` module
and Python `float`/`int` and raises an `InputError` naming the exact line (line 1 is
the header). The slow path is the authority on what is accepted; it runs only on bad
files.
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

__all__ = ["read_pulses", "write_pulses"]

_TIME = "time"
_INDEX = "index"


def _read_header(path: Path) -> list[str]:
    if not path.is_file():
        raise InputError(
            path, "file", str(path), "pulse file does not exist", fix="check the 'pulses' path in the flight config"
        )
    with open(path, "rb") as f:
        raw = f.readline()
    try:
        first = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(path, "line 1", raw[err.start : err.end], "header is not valid UTF-8") from None
    if not first.strip():
        raise InputError(
            path,
            "line 1",
            first,
            "file is empty (no header line)",
            fix="the first line must be a CSV header with a 'time' column",
        )
    try:
        header = [h.strip() for h in next(csv.reader([first]))]
    except csv.Error as err:  # e.g. a bare carriage return inside the header line
        raise InputError(
            path,
            "line 1",
            first,
            f"header is not a CSV line: {err}",
            fix="the first line must be a CSV header with a 'time' column",
        ) from None
    if _TIME not in header:
        raise InputError(
            path, "header", header, "required column 'time' is missing", fix="name the GPS-seconds column 'time'"
        )
    for name in (_TIME, _INDEX):
        if header.count(name) > 1:
            raise InputError(path, "header", header, f"column {name!r} appears more than once")
    return header


def _fast(path: Path, header: list[str]):
    """Parse with numpy; return (t, index) or None if anything looks wrong."""
    i_t = header.index(_TIME)
    i_i = header.index(_INDEX) if _INDEX in header else None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data"
            if i_i is None:
                t = np.loadtxt(
                    path,
                    delimiter=",",
                    skiprows=1,
                    usecols=(i_t,),
                    dtype=np.float64,
                    comments=None,
                    quotechar='"',
                    encoding="utf-8",
                    ndmin=1,
                )
                idx = np.arange(t.shape[0], dtype=np.int64)
            else:
                rec = np.loadtxt(
                    path,
                    delimiter=",",
                    skiprows=1,
                    usecols=(i_t, i_i),
                    dtype=np.dtype([("t", "f8"), ("i", "i8")]),
                    comments=None,
                    quotechar='"',
                    encoding="utf-8",
                    ndmin=1,
                )
                t = np.ascontiguousarray(rec["t"])
                idx = np.ascontiguousarray(rec["i"])
    except (ValueError, UnicodeDecodeError, IndexError):
        return None
    if t.shape[0] == 0 or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        return None
    if i_i is not None and np.unique(idx).shape[0] != idx.shape[0]:
        return None
    return t, idx


def _parse_float(s: str) -> float | None:
    s = s.strip()
    if not s or "_" in s:
        return None
    try:
        return float(s)
    except ValueError:
        return None


def _parse_int(s: str) -> int | None:
    s = s.strip()
    if not s or "_" in s:
        return None
    try:
        v = int(s, 10)
    except ValueError:
        return None
    return v if -(2**63) <= v < 2**63 else None


def _slow(path: Path, header: list[str]):
    """Line-by-line parse that raises an InputError at the first bad line."""
    i_t = header.index(_TIME)
    i_i = header.index(_INDEX) if _INDEX in header else None
    need = max(i_t, i_i if i_i is not None else -1) + 1
    times: list[float] = []
    index: list[int] = []
    seen_index: dict[int, int] = {}
    line_no = 1
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        bad_line = data.count(b"\n", 0, err.start) + 1
        raise InputError(path, f"line {bad_line}", data[err.start : err.end], "not valid UTF-8") from None
    f = io.StringIO(text, newline="")
    f.readline()
    reader = csv.reader(f)
    prev_line = 1
    try:
        for row in reader:
            line_no = reader.line_num + 1
            if not row or all(not c.strip() for c in row):
                continue  # blank line
            if len(row) < need:
                col = _TIME if len(row) <= i_t else _INDEX
                raise InputError(
                    path,
                    f"line {line_no} column {col}",
                    ",".join(row),
                    f"row has {len(row)} fields, the header has {len(header)}",
                )
            s = row[i_t]
            t = _parse_float(s)
            if t is None:
                raise InputError(path, f"line {line_no} column time", s, "not a number")
            if not math.isfinite(t):
                raise InputError(path, f"line {line_no} column time", s, "time is not finite")
            if times and not t > times[-1]:
                what = (
                    "duplicated time (equal to line %d)"
                    if t == times[-1]
                    else "unsorted: time is earlier than on line %d"
                ) % prev_line
                raise InputError(
                    path,
                    f"line {line_no} column time",
                    s,
                    f"times not strictly increasing: {what}",
                    fix="one row per pulse, in time order",
                )
            if i_i is not None:
                s_i = row[i_i]
                k = _parse_int(s_i)
                if k is None:
                    raise InputError(path, f"line {line_no} column index", s_i, "index is not an integer (int64)")
                if k in seen_index:
                    raise InputError(
                        path, f"line {line_no} column index", s_i, f"duplicate index (also on line {seen_index[k]})"
                    )
                seen_index[k] = line_no
                index.append(k)
            times.append(t)
            prev_line = line_no
    except csv.Error as err:
        raise InputError(path, f"line {line_no + 1}", "", f"CSV syntax error: {err}") from None
    if not times:
        raise InputError(path, "data rows", 0, "file has a header but no pulses")
    t_arr = np.array(times, dtype=np.float64)
    idx = np.array(index, dtype=np.int64) if i_i is not None else np.arange(t_arr.shape[0], dtype=np.int64)
    return t_arr, idx


def read_pulses(path) -> tuple[np.ndarray, np.ndarray]:
    """Read and validate a radar pulse file.

    Parameters
    ----------
    path : str or path-like
        UTF-8 CSV with a header line and a ``time`` column; optional ``index``.

    Returns
    -------
    t_gps_s : (N,) float64
        Pulse times, GPS seconds since the start of the flight's GPS week, strictly
        increasing, parsed with full float64 precision.
    index : (N,) int64
        Pulse numbers from the ``index`` column, or 0..N-1 when it is absent.

    Raises
    ------
    InputError
        With the file, ``"line K column time"`` (or ``index``; line 1 is the header)
        and the offending text, for: a missing file, an empty file or one without
        data rows, a missing ``time`` column, an unparsable or non-finite time, a
        non-integer or duplicate index, and times that are not strictly increasing
        (says whether duplicated or unsorted).
    """
    path = Path(path)
    header = _read_header(path)
    got = _fast(path, header)
    if got is not None:
        return got
    return _slow(path, header)


def write_pulses(path, t_gps_s, index=None) -> None:
    """Write a pulse file (for the simulator and tests).

    Parameters
    ----------
    path : str or path-like
        Output CSV (overwritten). Header ``index,time``.
    t_gps_s : (N,) float
        Pulse times, GPS seconds of week. Written with ``repr`` (shortest string that
        reads back to the identical float64), so no precision is lost.
    index : (N,) int, optional
        Pulse numbers; default 0..N-1.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"t_gps_s: expected shape (N,), got {t.shape}")
    idx = np.arange(t.shape[0]) if index is None else np.asarray(index)
    if idx.shape != t.shape:
        raise ValueError(f"index: expected shape {t.shape}, got {idx.shape}")
    if idx.dtype.kind not in "iu":
        raise TypeError(f"index: expected integers, got dtype {idx.dtype}")
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write("index,time\n")
        f.writelines(f"{i},{x!r}\n" for i, x in zip(idx.tolist(), t.tolist()))
