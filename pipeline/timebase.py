"""Time bases: bag stamps (Unix/UTC nanoseconds) and GPS seconds of week (ICD section 3).

Two clocks, two names (CONVENTIONS):

- ``stamp_ns`` : int64 nanoseconds since the Unix epoch, UTC, as recorded in a bag
  ``header.stamp``.
- ``t_gps_s`` : float64 GPS seconds since the start of GPS week ``gps_week`` (the SBET
  and radar pulse time base, and the product's). Values may exceed 604800 s when a
  flight crosses a week boundary.

The conversion (ICD section 3) is::

    t_gps = t_unix + leap_seconds - 315964800 - 604800 * gps_week

It is done in exact int64 nanoseconds and only the final difference (a few 1e5 s) is
converted to float64, whose resolution there is ~1.2e-10 s, so the product keeps
sub-nanosecond-to-nanosecond resolution (the ICD asks for sub-microsecond).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np

__all__ = [
    "GPS_EPOCH_UNIX_S",
    "SECONDS_PER_WEEK",
    "LEAP_SECONDS_TABLE",
    "leap_seconds_for",
    "unix_ns_to_gps_s",
    "gps_s_to_unix_ns",
    "gps_week_start_iso",
    "gps_week_dates",
    "LEAP_SECONDS_KNOWN_UNTIL",
    "ProductEpoch",
    "product_epoch",
    "leap_second_problem",
]

#: Unix time of the GPS epoch 1980-01-06T00:00:00Z, s.
GPS_EPOCH_UNIX_S = 315964800
#: Length of one GPS week, s.
SECONDS_PER_WEEK = 604800
_NS = 1_000_000_000

_GPS_EPOCH_DATE = _dt.datetime(1980, 1, 6)

#: GPS-UTC (s), each value valid from the given UTC date (00:00:00 UTC) on.
#: Source: IERS Bulletin C / USNO; GPS-UTC = TAI-UTC - 19 s.
LEAP_SECONDS_TABLE: tuple[tuple[_dt.date, int], ...] = (
    (_dt.date(1980, 1, 6), 0),
    (_dt.date(1981, 7, 1), 1),
    (_dt.date(1982, 7, 1), 2),
    (_dt.date(1983, 7, 1), 3),
    (_dt.date(1985, 7, 1), 4),
    (_dt.date(1988, 1, 1), 5),
    (_dt.date(1990, 1, 1), 6),
    (_dt.date(1991, 1, 1), 7),
    (_dt.date(1992, 7, 1), 8),
    (_dt.date(1993, 7, 1), 9),
    (_dt.date(1994, 7, 1), 10),
    (_dt.date(1996, 1, 1), 11),
    (_dt.date(1997, 7, 1), 12),
    (_dt.date(1999, 1, 1), 13),
    (_dt.date(2006, 1, 1), 14),
    (_dt.date(2009, 1, 1), 15),
    (_dt.date(2012, 7, 1), 16),
    (_dt.date(2015, 7, 1), 17),
    (_dt.date(2017, 1, 1), 18),
)

#: The table is known complete before this date: IERS Bulletin C 70 (July 2025) announced no
#: leap second at the end of December 2025, so the next possible step is 2026-07-01. A
#: configured ``leap_seconds`` that differs from the table is an error for flights before it
#: (``pipeline.io.config``); after it the table may be out of date and the config's value is
#: taken. Update together with the table.
LEAP_SECONDS_KNOWN_UNTIL = _dt.date(2026, 7, 1)

# The same table as Unix seconds (UTC) of each step, for integer look-ups.
_STEP_UNIX_S = np.array(
    [int(_dt.datetime(d.year, d.month, d.day, tzinfo=_dt.timezone.utc).timestamp()) for d, _ in LEAP_SECONDS_TABLE],
    dtype=np.int64,
)
_STEP_LEAP_S = np.array([v for _, v in LEAP_SECONDS_TABLE], dtype=np.int64)


def leap_seconds_for(stamp_ns_or_date) -> int:
    """GPS-UTC leap seconds in effect at a UTC instant or date.

    Parameters
    ----------
    stamp_ns_or_date : int, numpy integer, datetime.date, datetime.datetime or str
        An integer is nanoseconds since the Unix epoch (UTC, like a bag
        ``header.stamp``). A ``datetime`` (naive = UTC), a ``date`` (its 00:00:00 UTC)
        or an ISO 8601 string (``"2024-03-01"`` or ``"2024-03-01T12:00:00"``).

    Returns
    -------
    int
        GPS-UTC in seconds (18 since 2017-01-01).

    Raises
    ------
    ValueError
        For instants before the GPS epoch 1980-01-06.
    TypeError
        For an unsupported argument type (floats are refused: a stamp is an integer).

    Notes
    -----
    The table ends with the last announced step (2017-01-01). A future leap second
    must be added to ``LEAP_SECONDS_TABLE``; until then a flight config can give
    ``leap_seconds`` explicitly (ICD section 3).
    """
    x = stamp_ns_or_date
    if isinstance(x, str):
        try:
            x = _dt.datetime.fromisoformat(x)
        except ValueError as err:
            raise ValueError(f"leap_seconds_for: cannot parse date {x!r}: {err}") from None
    if isinstance(x, _dt.datetime):
        if x.tzinfo is None:
            x = x.replace(tzinfo=_dt.timezone.utc)
        unix_s = int(np.floor(x.timestamp()))
    elif isinstance(x, _dt.date):
        unix_s = int(_dt.datetime(x.year, x.month, x.day, tzinfo=_dt.timezone.utc).timestamp())
    elif isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        unix_s = int(x) // _NS
    else:
        raise TypeError(
            f"leap_seconds_for: expected int stamp_ns, date, datetime or ISO string, got {type(x).__name__}"
        )
    i = int(np.searchsorted(_STEP_UNIX_S, unix_s, side="right")) - 1
    if i < 0:
        raise ValueError(f"leap_seconds_for: {stamp_ns_or_date!r} is before the GPS epoch 1980-01-06")
    return int(_STEP_LEAP_S[i])


def _as_int64_ns(stamp_ns) -> np.ndarray:
    a = np.asarray(stamp_ns)
    if a.dtype.kind not in "iu":
        raise TypeError(f"stamp_ns: expected an integer array (int64 ns), got dtype {a.dtype}")
    if a.dtype.kind == "u" and a.size and int(a.max()) > np.iinfo(np.int64).max:
        raise ValueError("stamp_ns: value exceeds int64 range")
    return a.astype(np.int64, copy=False)


def _offset_ns(gps_week: int, leap_seconds: int) -> int:
    """Nanoseconds to add to a Unix stamp to get GPS ns since the week start."""
    return (int(leap_seconds) - GPS_EPOCH_UNIX_S - SECONDS_PER_WEEK * int(gps_week)) * _NS


def unix_ns_to_gps_s(stamp_ns, gps_week: int, leap_seconds: int) -> np.ndarray:
    """Convert bag stamps (Unix ns, UTC) to GPS seconds of week (ICD section 3).

    ``t_gps = t_unix + leap_seconds - 315964800 - 604800 * gps_week``, evaluated in
    exact int64 nanoseconds; only the result is converted to float64.

    Parameters
    ----------
    stamp_ns : array_like of int, shape (N,) or scalar
        Nanoseconds since the Unix epoch, UTC.
    gps_week : int
        GPS week of the flight (the SBET's week).
    leap_seconds : int
        GPS-UTC, s (see `leap_seconds_for`).

    Returns
    -------
    t_gps_s : numpy.ndarray of float64, same shape as `stamp_ns`
        GPS seconds since the start of `gps_week` (may be < 0 or > 604800).
    """
    d_ns = _as_int64_ns(stamp_ns) + np.int64(_offset_ns(gps_week, leap_seconds))
    # Split into whole seconds and the ns remainder: exact integer parts, one rounding each.
    whole_s, rem_ns = np.divmod(d_ns, np.int64(_NS))
    return whole_s.astype(np.float64) + rem_ns.astype(np.float64) / 1e9


def gps_s_to_unix_ns(t_gps_s, gps_week: int, leap_seconds: int) -> np.ndarray:
    """Convert GPS seconds of week back to Unix nanoseconds (UTC), inverse of `unix_ns_to_gps_s`.

    Parameters
    ----------
    t_gps_s : array_like of float, shape (N,) or scalar
        GPS seconds since the start of `gps_week`.
    gps_week : int
        GPS week.
    leap_seconds : int
        GPS-UTC, s.

    Returns
    -------
    stamp_ns : numpy.ndarray of int64, same shape
        Nanoseconds since the Unix epoch, rounded to the nearest ns. Round trip
        ``gps_s_to_unix_ns(unix_ns_to_gps_s(s))`` is exact for |t_gps_s| < ~4e6 s.

    Raises
    ------
    ValueError
        If any value is not finite.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError("t_gps_s: expected finite values, got NaN or inf")
    whole = np.floor(t)
    frac_ns = np.rint((t - whole) * 1e9).astype(np.int64)  # t - floor(t) is exact
    d_ns = whole.astype(np.int64) * np.int64(_NS) + frac_ns
    return d_ns - np.int64(_offset_ns(gps_week, leap_seconds))


def _week_start(gps_week: int) -> _dt.datetime:
    if int(gps_week) != gps_week or gps_week < 0:
        raise ValueError(f"gps_week: expected a non-negative integer, got {gps_week!r}")
    return _GPS_EPOCH_DATE + _dt.timedelta(weeks=int(gps_week))


def gps_week_dates(gps_week: int) -> tuple[_dt.date, _dt.date]:
    """First and last calendar day (GPS time scale) of a GPS week."""
    start = _week_start(gps_week).date()
    return start, start + _dt.timedelta(days=6)


def gps_week_start_iso(gps_week: int) -> str:
    """Start of a GPS week as ``YYYY-mm-ddTHH:MM:SS`` in the GPS time scale.

    For the product's ``/pulse/time`` ``units = "seconds since <this>"`` (ICD section 5).

    Parameters
    ----------
    gps_week : int
        GPS week number (0 = 1980-01-06).

    Returns
    -------
    str
        E.g. week 0 -> ``"1980-01-06T00:00:00"``.
    """
    return _week_start(gps_week).strftime("%Y-%m-%dT%H:%M:%S")


# ------------------------------------------------------------------ product epoch (ICD 5, v1.1)

_DAY_S = 86400


@dataclass(frozen=True)
class ProductEpoch:
    """The UTC epoch of both products' UTC times (``trajectories.h5`` ``time``, ``/pulse/time_utc``).

    ``iso`` is 00:00:00 UTC of a day (``"YYYY-mm-ddT00:00:00"``, for ``units = "seconds since
    <iso>"``); ``offset_s`` is that instant in the flight's time base, GPS seconds since the start
    of ``gps_week`` (an integer, so ``t_utc = t_gps_s - offset_s`` is exact or within one rounding).
    Valid while GPS-UTC stays ``leap_seconds`` (:func:`check_leap_seconds` makes sure of that).
    """

    iso: str
    offset_s: int

    @property
    def units(self) -> str:
        return f"seconds since {self.iso}"

    def utc_s(self, t_gps_s) -> np.ndarray:
        """UTC seconds since the epoch of GPS seconds of week (float64)."""
        return np.asarray(t_gps_s, np.float64) - np.float64(self.offset_s)


def product_epoch(t_gps_s: float, gps_week: int, leap_seconds: int) -> ProductEpoch:
    """00:00:00 UTC of the day of the instant ``t_gps_s`` (GPS seconds of ``gps_week``).

    A flight that crosses a UTC midnight keeps the epoch of its first instant: later times run
    past 86400 s (CF and ISCE3 read them so; ISCE3 advises an epoch within about a day).
    """
    if not np.isfinite(t_gps_s):
        raise ValueError(f"product_epoch: t_gps_s must be finite, got {t_gps_s!r}")
    _week_start(gps_week)  # checks gps_week
    to_unix = GPS_EPOCH_UNIX_S + SECONDS_PER_WEEK * int(gps_week) - int(leap_seconds)
    unix_s = int(np.floor(t_gps_s)) + to_unix
    midnight = unix_s - unix_s % _DAY_S
    iso = _dt.datetime.fromtimestamp(midnight, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")
    return ProductEpoch(iso, midnight - to_unix)


def leap_second_problem(
    t_first_gps_s: float, t_last_gps_s: float, gps_week: int, leap_seconds: int, from_table: bool
) -> str | None:
    """Why a flight's UTC times cannot be written with one ``leap_seconds``, or None.

    - a step of :data:`LEAP_SECONDS_TABLE` inside ``[t_first, t_last]``: UTC repeats a second
      there, so no uniform UTC grid (ISCE3's orbits) and no single CF epoch can label both sides;
      such a flight is refused (split it at the step);
    - ``from_table``: the table's value at the flight differs from the one taken at the start of
      the GPS week (a step earlier in the same week): every UTC time would be 1 s off.
    A ``leap_seconds`` given in the flight config is trusted (it may be a step newer than the table).
    """
    to_unix = GPS_EPOCH_UNIX_S + SECONDS_PER_WEEK * int(gps_week) - int(leap_seconds)
    u0, u1 = int(np.floor(t_first_gps_s)) + to_unix, int(np.ceil(t_last_gps_s)) + to_unix
    i = np.flatnonzero((_STEP_UNIX_S > u0) & (_STEP_UNIX_S <= u1 + 1))
    if i.size:
        step = _dt.datetime.fromtimestamp(int(_STEP_UNIX_S[i[0]]), _dt.timezone.utc)
        return (
            f"the flight [{t_first_gps_s:.3f}, {t_last_gps_s:.3f}] s of GPS week {gps_week} crosses "
            f"the leap second before {step:%Y-%m-%dT%H:%M:%S} UTC (GPS-UTC "
            f"{int(_STEP_LEAP_S[i[0]]) - 1} -> {int(_STEP_LEAP_S[i[0]])} s): not supported, "
            "process the parts before and after it as two flights"
        )
    if from_table:
        at_flight = leap_seconds_for(u0 * _NS)
        if at_flight != int(leap_seconds):
            return (
                f"leap_seconds = {leap_seconds} (the table at the start of GPS week {gps_week}) but "
                f"GPS-UTC is {at_flight} s during the flight: give leap_seconds: {at_flight} in the "
                "flight config"
            )
    return None
