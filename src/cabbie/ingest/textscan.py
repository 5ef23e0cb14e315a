"""A compiled scanner of ``lat lon occupancy time`` text lines (the Cabspotting format).

The scanner is a fast path, not a second parser: it accepts only lines whose value it can
compute *exactly* as DuckDB's casts in the reader's SQL would (``try_cast(.. AS DOUBLE)``,
``try_cast(.. AS BIGINT)::DOUBLE``) and hands every other line, with its number, back to that
SQL. A strict line is ``D SP D SP [01] SP I`` followed by any ``\\r`` and the newline (or the end
of the data), where ``D`` is ``-?digits(.digits)?`` with at most 15 digits in all and ``I`` is
``-?digits`` with at most 18. Such a ``D`` is ``m / 10**k`` with ``m < 2**53`` and ``10**k``
both exact doubles, so one IEEE division gives the correctly rounded value, the value DuckDB's
(correctly rounding) cast gives; ``I`` is an exact int64 converted as DuckDB converts it.
Blank lines, leading or doubled spaces, tabs, exponents, long mantissas, other occupancy codes
and damaged lines all go to the SQL, so the rows that come out are the SQL's rows.

The kernel is compiled without the GIL: the reader runs it on several files at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

_NL, _CR, _SP, _DOT, _MINUS, _ZERO, _ONE = 10, 13, 32, 46, 45, 48, 49
_MAX_DEC_DIGITS = 15  # m < 10**15 < 2**53: exact
_MAX_INT_DIGITS = 18  # < 10**18 < 2**63: exact
_POW10 = np.array([float(10**k) for k in range(_MAX_DEC_DIGITS + 1)])  # exact up to 10**22


@dataclass
class Scanned:
    """One text's lines: the strict ones parsed, the others left for the SQL.

    ``line`` (1-based), ``lat``, ``lon``, ``occupied``, ``t`` per strict line, in line order;
    ``other_line``, ``other_start``, ``other_end``: number and byte span (without the newline)
    of every other line, in line order. ``n_lines`` counts both (a final newline ends the last
    line; it does not start an empty one).
    """

    line: npt.NDArray[np.int64]
    lat: npt.NDArray[np.float64]
    lon: npt.NDArray[np.float64]
    occupied: npt.NDArray[np.bool_]
    t: npt.NDArray[np.float64]
    other_line: npt.NDArray[np.int64]
    other_start: npt.NDArray[np.int64]
    other_end: npt.NDArray[np.int64]
    n_lines: int


def scan_fixes(data: bytes) -> Scanned:
    """Scan ``data`` (one file's text) into strict fixes and the other lines' spans."""
    buf = np.frombuffer(data, dtype=np.uint8)
    n_lines = data.count(b"\n") + (1 if data and not data.endswith(b"\n") else 0)
    lat = np.empty(n_lines)
    lon = np.empty(n_lines)
    t = np.empty(n_lines)
    occ = np.empty(n_lines, dtype=np.bool_)
    strict = np.empty(n_lines, dtype=np.bool_)
    start = np.empty(n_lines, dtype=np.int64)
    end = np.empty(n_lines, dtype=np.int64)
    _scan(buf, lat, lon, occ, t, strict, start, end, _POW10)
    line = np.arange(1, n_lines + 1, dtype=np.int64)
    if strict.all():  # the common case: nothing to select
        none = np.zeros(0, dtype=np.int64)
        return Scanned(line, lat, lon, occ, t, none, none, none, n_lines)
    other = ~strict
    return Scanned(
        line[strict],
        lat[strict],
        lon[strict],
        occ[strict],
        t[strict],
        line[other],
        start[other],
        end[other],
        n_lines,
    )


@numba.njit(nogil=True, cache=True)
def _scan(buf, lat, lon, occ, t, strict, start, end, pow10):  # type: ignore[no-untyped-def]
    """Fill the per-line outputs; ``strict[k]`` says whether line k's values were parsed.

    One pass: a line is parsed field by field as it is read; only a line that fails is
    searched for its newline. (Shaped for speed: helpers that return tuples, or a first pass
    for the line ends, ran at half the speed.)
    """
    n = len(buf)
    pos = 0
    for k in range(len(strict)):
        start[k] = pos
        ok = False
        a, i, good = _decimal(buf, pos, n, pow10)
        if good and i < n and buf[i] == _SP:
            b, i, good = _decimal(buf, i + 1, n, pow10)
            if good and i + 2 < n and buf[i] == _SP and buf[i + 2] == _SP:
                o = buf[i + 1]
                i += 3
                neg = i < n and buf[i] == _MINUS
                if neg:
                    i += 1
                m = 0
                digits = 0
                while i < n:
                    d = np.int64(buf[i]) - _ZERO
                    if d < 0 or d > 9:
                        break
                    m = m * 10 + d
                    digits += 1
                    i += 1
                while i < n and buf[i] == _CR:
                    i += 1
                if (
                    _ZERO <= o <= _ONE
                    and 0 < digits <= _MAX_INT_DIGITS
                    and (i == n or buf[i] == _NL)
                ):
                    ok = True
                    lat[k], lon[k], occ[k] = a, b, o == _ONE
                    t[k] = float(-m if neg else m)
                    end[k] = i
        if not ok:  # a line for the SQL: find where it ends
            i = pos
            while i < n and buf[i] != _NL:
                i += 1
            end[k] = i
            while end[k] > pos and buf[end[k] - 1] == _CR:
                end[k] -= 1
        strict[k] = ok
        pos = i + 1


@numba.njit(nogil=True, cache=True)
def _decimal(buf, i, n, pow10):  # type: ignore[no-untyped-def]
    """Parse ``-?digits(.digits)?`` at ``i``: (value, index after it, ok)."""
    neg = i < n and buf[i] == _MINUS
    if neg:
        i += 1
    m = 0
    digits = 0
    while i < n:
        d = np.int64(buf[i]) - _ZERO
        if d < 0 or d > 9:
            break
        m = m * 10 + d
        digits += 1
        i += 1
    frac = 0
    if i < n and buf[i] == _DOT:
        i += 1
        while i < n:
            d = np.int64(buf[i]) - _ZERO
            if d < 0 or d > 9:
                break
            m = m * 10 + d
            frac += 1
            i += 1
        if frac == 0:
            return 0.0, i, False
    if digits == 0 or digits + frac > _MAX_DEC_DIGITS:
        return 0.0, i, False
    value = m / pow10[frac]  # m < 2**53 and 10**frac are exact: one correctly rounded division
    return (-value if neg else value), i, True
