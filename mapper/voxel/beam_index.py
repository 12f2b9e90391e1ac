"""Beam lookups of a sonar fan, compiled with numba: which beam a bearing falls in, which
beams a bearing interval reaches, and the minimum or maximum of a per-beam value over a
span of beams.

Why compiled: the per-voxel carving and veto tests ran these as NumPy passes over every
candidate voxel (about fifteen gathers, clips and comparisons, each a temporary array);
as scalar functions called from the voxel loops they cost a few instructions. Each one is
the arithmetic of the former NumPy form, in the same precision (float32 bearings; the
span's bounds compared in the caller's precision), so every index is the same.

In the voxel loops these are called unconditionally, never inside a branch or after an
early ``continue``: numba then reference-counts the tables' arrays on every iteration
(measured: a span lookup three times slower).
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numba
import numpy as np


class BeamTable(NamedTuple):
    """Beam lookup of one bearing table (:func:`beam_table`)."""

    bearings32: np.ndarray
    """(n,) float32 beam centres (rad)."""
    edges: np.ndarray
    """(n + 1,) float32 mid-bearings padded with -inf / +inf; unused for one beam."""
    start: np.float32
    """Bearing (rad) of cell 0 of ``lut``."""
    cells_per_rad: np.float32
    lut: np.ndarray
    """(cells,) intp: the beam of each cell's lower bound."""
    first: np.float32
    """Bearing (rad) of beam 0, and beams per radian: :func:`guess_beam`'s even table."""
    beams_per_rad: np.float32
    own_beams: bool
    """Whether :func:`beam_of` gives every beam for its own centre (float32), checked
    when the table is built: then a beam whose centre lies in ``[lo, hi]`` is in
    ``lobe_beams(lo, hi)`` (false only for beams closer than float32 tells apart)."""


def beam_table(bearings: np.ndarray) -> BeamTable:
    """The lookup of a strictly increasing bearing table (rad), cached per table."""
    return _beam_table(np.ascontiguousarray(bearings, np.float64).tobytes())


@lru_cache(maxsize=16)
def _beam_table(bearings_bytes: bytes) -> BeamTable:
    """The cells are a quarter of the narrowest beam, so a bearing is at most one beam from
    its cell's entry and one comparison each way makes it exact: the same index as
    ``np.searchsorted(edges, theta)``, without a binary search per voxel."""
    b = np.frombuffer(bearings_bytes, dtype=np.float64)
    b32 = b.astype(np.float32)
    if len(b) < 2:
        dummy = np.zeros(1, np.float32)
        return BeamTable(
            b32,
            dummy,
            np.float32(0),
            np.float32(0),
            np.zeros(1, np.intp),
            b32[0],
            np.float32(0),
            True,
        )
    edges = ((b[1:] + b[:-1]) / 2).astype(np.float32)
    step = float(np.diff(b).min()) / 4
    lo = float(b[0]) - 2 * float(np.diff(b[:2])[0]) - step
    n = int(np.ceil((float(b[-1]) - lo) / step)) + 8
    cells = (lo + step * np.arange(n)).astype(np.float32)
    lut = np.searchsorted(edges, cells).astype(np.intp)
    padded = np.concatenate([[-np.inf], edges, [np.inf]]).astype(np.float32)
    per_rad = np.float32((len(b) - 1) / (b[-1] - b[0]))
    tab = BeamTable(
        b32, padded, np.float32(lo), np.float32(1.0 / step), lut, b32[0], per_rad, False
    )
    return tab._replace(own_beams=bool(_own_beams(tab)))


@numba.njit(cache=True, nogil=True)
def _own_beams(tab):
    for j in range(len(tab.bearings32)):
        if beam_of(tab.bearings32[j], tab) != j:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def beam_of(theta, tab):
    """The beam whose edges hold bearing ``theta`` (rad, taken as float32), i.e.
    ``searchsorted(edges, theta)``; exact inside the fan, clipped to a beam outside it."""
    n = len(tab.bearings32)
    if n < 2:
        return 0
    t = np.float32(theta)
    c = np.intp((t - tab.start) * tab.cells_per_rad)  # truncation, as NumPy's astype
    c = min(max(c, 0), len(tab.lut) - 1)
    e = tab.lut[c]  # candidate beam; the edges are shifted by one: edges[e + 1] = mid e
    if t > tab.edges[e + 1]:
        e += 1
    if t <= tab.edges[e]:
        e -= 1
    return min(max(e, 0), n - 1)


@numba.njit(cache=True, nogil=True)
def lobe_beams(lo, hi, tab):
    """First and last beam whose centre lies in ``[lo, hi]`` (rad; compared in their own
    precision); ``j0 > j1`` when none does (a gap wider than the lobe in an uneven
    bearing table)."""
    n = len(tab.bearings32)
    j0 = beam_of(lo, tab)
    if tab.bearings32[j0] < lo:
        j0 += 1
    j1 = beam_of(hi, tab)
    if tab.bearings32[j1] > hi:
        j1 -= 1
    return min(max(j0, 0), n - 1), min(max(j1, 0), n - 1)


@numba.njit(cache=True, nogil=True)
def beam_span(lo, hi, near, tab):
    """The beams a sphere's lobe interval ``[lo, hi]`` reaches: :func:`lobe_beams`, and
    where that is empty the beam ``near``, which callers take as :func:`beam_of` the
    sphere's bearing: they look it up beforehand, never in a branch (module docstring)."""
    j0, j1 = lobe_beams(lo, hi, tab)
    if j0 > j1:
        j0 = near
        j1 = near
    return j0, j1


@numba.njit(cache=True, nogil=True)
def guess_beam(theta, tab):
    """A beam near bearing ``theta`` (rad, float32) by arithmetic alone: the nearest in
    an even bearing table, any beam otherwise. A caller checks that its centre lies where
    it needs it (no table lookup: a third of the cost of :func:`beam_of`)."""
    g = np.intp((theta - tab.first) * tab.beams_per_rad + np.float32(0.5))
    return min(max(g, 0), len(tab.bearings32) - 1)


class SpanTables(NamedTuple):
    """Range-minimum and -maximum tables of one per-beam array (:func:`span_tables`):
    level ``l`` holds the min / max over ``2**l`` beams from each beam, flattened
    (levels x beams), so a span query is two lookups."""

    mins: np.ndarray
    maxs: np.ndarray
    levels: np.ndarray
    """(n + 1,) intp: ``floor(log2(s))``, the level of a span of ``s`` beams."""
    n: int


def span_tables(values: np.ndarray) -> SpanTables:
    """Sparse tables of ``values`` (n,) (float64)."""
    v = np.ascontiguousarray(values, np.float64)
    levels = _levels(len(v))
    mins, maxs = _sparse_tables(v, int(levels[-1]) + 1)
    return SpanTables(mins, maxs, levels, len(v))


@numba.njit(cache=True, nogil=True)
def _sparse_tables(v, n_levels):
    """Flattened (levels x n) minima and maxima over ``2**l`` values from each index;
    +inf / -inf where the run would pass the end."""
    n = len(v)
    mins = np.full(n_levels * n, np.inf)
    maxs = np.full(n_levels * n, -np.inf)
    mins[:n] = v
    maxs[:n] = v
    for lv in range(1, n_levels):
        half = 1 << (lv - 1)
        row, prev = lv * n, (lv - 1) * n
        for j in range(n - 2 * half + 1):
            mins[row + j] = min(mins[prev + j], mins[prev + j + half])
            maxs[row + j] = max(maxs[prev + j], maxs[prev + j + half])
    return mins, maxs


@lru_cache(maxsize=16)
def _levels(n: int) -> np.ndarray:
    # a table, not a loop of shifts: the loop's mispredicted exit cost a third of a query
    return np.array([max(s, 1).bit_length() - 1 for s in range(n + 1)], np.intp)


@numba.njit(cache=True, nogil=True)
def span_min(tab, j0, j1):
    """Minimum of the values over beams ``[j0, j1]`` (of beams ``j0`` and ``j1`` if ``j1 < j0``)."""
    level = tab.levels[max(j1 - j0 + 1, 1)]
    row = level * tab.n
    return min(tab.mins[row + j0], tab.mins[row + j1 - (1 << level) + 1])


@numba.njit(cache=True, nogil=True)
def span_max(tab, j0, j1):
    """Maximum of the values over beams ``[j0, j1]`` (of beams ``j0`` and ``j1`` if ``j1 < j0``)."""
    level = tab.levels[max(j1 - j0 + 1, 1)]
    row = level * tab.n
    return max(tab.maxs[row + j0], tab.maxs[row + j1 - (1 << level) + 1])
