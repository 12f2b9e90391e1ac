"""Detection gates referenced to each image's own noise floor instead of absolute grey levels.

Why: imaging-sonar displays are 8-bit log-compressed (dB) images, so the operator's gain is
an additive shift of the grey levels. An absolute gate (``FusionConfig.min_intensity = 120``)
then means a different echo strength at every gain: the same simulated dive 8 dB darker lost
93 % of its fused points. CFAR's multiplicative threshold ``alpha * mu`` on grey levels is
not gain-invariant either: a shift ``s`` turns ``g > alpha mu`` into
``g > alpha mu - (alpha - 1) s``, because the log scale's zero is the display floor.

What this module does, per image:

1. **Noise level.** Fully developed speckle on receiver noise has exponential power, so its
   dB value has a fixed shape (10 log10 E, E ~ Exp(1)) and only its location moves with
   the gain. In each tile (``tile`` x ``tile`` pixels) the level ``L`` at which at least
   half the pixels lie below is found from the tile's histogram, and the noise mean
   follows from the exponential law: ``a = L - log10(-ln(1 - F(L))) * 10 / db_per_count``,
   ``F(L)`` the fraction below ``L``. Where the noise is mostly under the display floor
   (dark gains) ``L`` is the first level above the floor and ``F`` the clipped fraction,
   so the estimate extrapolates below the display instead of stopping at grey level 0.
   The image's level is a low quantile (``quantile``) of its tile estimates: tiles full of
   seabed or structure read high, and only a minority of noise-only tiles is needed.
2. **SNR image.** Every pixel becomes ``y = max(0, (g - a) * db_per_count + floor_db)``
   (dB): its level above the noise mean, on a log scale that starts ``floor_db`` below the
   noise mean. Pixels at the display floor carry the expected ``y`` of noise below it,
   so a darker display gives the same CFAR background rather than a background of zeros.
3. **Gates and CFAR** run on ``y``: a feature needs ``y > min_snr_db + floor_db`` (an SNR
   in dB), the free-space first return ``first_return_min_snr_db``, and CFAR's
   ``alpha * mu`` compares the cell with its background on the same noise-referenced scale.

4. **Free-space gate check.** The first-return gate is also raised, where needed, to the grey
   level that only ``exp(-10^(snr/10))`` of the pixels exceed (the share of speckle that SNR
   lets through), in the median of the quietest quarter of the tiles: a rank, so it holds
   when the display is not linear in dB, and a median, so echoes in some of those tiles do
   not lift it (a gate above an echo lets carving erase the object). Without it a display gamma of 0.7 put the median first
   return 4 m short, in the water; with it, within 2 cm (``benchmarks/display_gain.py``).

A display gain ``G`` moves ``g`` and ``a`` together, so ``y`` and every decision are
unchanged (up to quantisation and the clipping at both ends of the display). ``db_per_count``
is the display's compression (dB per grey level: a device setting, like the dB window),
not the gain. The defaults reproduce the 0 dB simulated display: noise mean 4 dB above the
62 dB window's floor, feature gate 120 (25.2 dB above the noise), first return 50 (8.2 dB).
A display gamma is a non-linear remap that the SNR scale does not undo (only the free-space
gate's rank check covers it); see ``benchmarks/display_gain.py`` for what it costs.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import special

from mapper.fusion.config import FusionError

#: Speckle noise's power is exponential with unit mean; its dB median lies this far below
#: the dB of its mean: 10 log10(ln 2).
_MEDIAN_DB = 10.0 * math.log10(math.log(2.0))


@dataclass(frozen=True)
class SnrScale:
    """Grey level ``x`` -> SNR (dB): ``max(0, x * scale + offset)`` in float32, and ``fill``
    where ``x < 1`` (the display floor)."""

    scale: np.float32
    offset: np.float32
    fill: np.float32


@dataclass(frozen=True)
class NoiseFloor:
    """The noise floor of one image, in its own grey levels.

    ``level`` is the grey level of the noise's mean power (it can be below 0 on a dark
    display: it is extrapolated under the floor), ``db_per_count`` the display's dB per grey
    level, ``floor_db`` where the SNR scale starts (dB below the noise mean) and ``fill_db``
    the SNR (dB, on that scale) given to pixels at the display floor (grey level 0).
    """

    level: float
    db_per_count: float
    floor_db: float
    fill_db: float
    #: (257,) median over the quietest quarter of the tiles of their share of pixels at or
    #: above each grey level (index 256: none): the image's own noise tail, whatever the
    #: display mapping, and robust to echoes in a minority of those tiles.
    quiet_tail: np.ndarray | None = None

    def snr_threshold(self, snr_db: float | None) -> float | None:
        """The SNR-scale value (dB) a pixel must exceed to be ``snr_db`` above the noise."""
        return None if snr_db is None else float(snr_db) + self.floor_db

    def grey_level(self, snr_db: float | None) -> float | None:
        """The grey-level gate equivalent to ``snr_db``: ``x > grey_level(s)`` exactly when
        ``to_snr(x) > snr_threshold(s)`` (for a gate above the floor's fill value)."""
        if snr_db is None:
            return None
        thr = float(snr_db) + self.floor_db
        if thr < self.fill_db:  # even the display floor passes: everything does
            return -math.inf
        return max(self.level + float(snr_db) / self.db_per_count, 0.0)

    def tail_level(self, fraction: float) -> float:
        """The grey-level gate that only ``fraction`` of the quiet (noise-only) pixels pass:
        a rank, so it holds under any monotone display mapping (gain, gamma, dB span)."""
        if self.quiet_tail is None:
            return -math.inf
        level = int(np.argmax(self.quiet_tail <= fraction))  # the tail ends at index 256
        return level - 0.5  # x > level - 0.5  <=>  x >= level (grey levels are integers)

    def first_return_gate(self, snr_db: float | None) -> float | None:
        """Gate of the free-space first return: the SNR gate, raised to the noise-tail rank
        that SNR implies for speckle (P(E > 10^(snr/10)) = exp(-10^(snr/10))) where the
        image's quiet tail is heavier than the speckle model: a display gamma below 1 or
        real noise that is not fully developed speckle would otherwise end every beam's free
        space in the water."""
        g = self.grey_level(snr_db)
        if g is None:
            return None
        return max(g, self.tail_level(math.exp(-(10.0 ** (float(snr_db) / 10.0)))))

    def snr_scale(self) -> SnrScale:
        """The float32 constants of :meth:`to_snr`."""
        return SnrScale(
            np.float32(self.db_per_count),
            np.float32(self.floor_db - self.level * self.db_per_count),
            np.float32(self.fill_db),
        )

    def to_snr(self, x: np.ndarray) -> np.ndarray:
        """Grey levels -> the SNR scale (float32 dB), elementwise (see module docstring)."""
        k = self.snr_scale()
        y = np.multiply(x, k.scale, dtype=np.float32)
        y += k.offset
        np.maximum(y, np.float32(0.0), out=y)
        y[np.asarray(x) < 1] = k.fill
        return y


@numba.njit(cache=True, nogil=True)
def _tile_histograms(x, tile, step, n_tc, n_t):
    """Grey-level histograms (n_t, 256) of the ``tile`` x ``tile`` tiles of ``x``, over the
    pixels of every ``step``-th row and beam, and the largest value seen. Levels are
    truncated to integers and negatives count as 0, as ``astype(np.uint8)`` of the clipped
    image does. Compiled: one read per pixel, where ``np.bincount`` of tile-offset levels
    needed three passes and a temporary; tile by tile along a row, so that no pixel pays
    for an integer division to find its tile (a third of the time)."""
    hist = np.zeros((n_t, 256), np.int64)
    vmax = -np.inf
    n_b = x.shape[1]
    for i in range(0, x.shape[0], step):
        base = (i // tile) * n_tc
        for tc in range(n_tc):
            h = hist[base + tc]
            j0 = tc * tile
            for j in range((j0 + step - 1) // step * step, min(j0 + tile, n_b), step):
                v = x[i, j]
                if v > vmax:
                    vmax = v
                level = int(v) if v > 0 else 0
                if level <= 255:
                    h[level] += 1
    return hist, vmax


@numba.njit(cache=True, nogil=True)
def _tile_medians(hist, min_count):
    """The tiles of ``hist`` (n_t, 256) with at least ``min_count`` pixels (edge tiles with
    a handful say little; if none has, those with any): their indices, pixel counts ``n``
    (float64), ``L = j + 1`` for their median level ``j`` (the first level with at least
    half the pixels at or below it) and ``-F``, F the share of pixels at or below ``j``, at
    most ``(n - 0.5) / n`` (an all-floor tile: a bound). The cumulative sums are integers,
    so any order gives NumPy's values."""
    n_t = hist.shape[0]
    n = np.empty(n_t, np.float64)
    for q in range(n_t):
        tot = 0
        for lv in range(256):
            tot += hist[q, lv]
        n[q] = np.float64(tot)
    m = 0
    for q in range(n_t):
        m += n[q] >= min_count
    floor = min_count if m else 1  # none has min_count: those with any
    if not m:
        for q in range(n_t):
            m += n[q] >= floor
    tiles = np.empty(m, np.int64)
    p = 0
    for q in range(n_t):
        if n[q] >= floor:
            tiles[p] = q
            p += 1
    n_ok = np.empty(m, np.float64)
    L = np.empty(m, np.float64)
    neg_F = np.empty(m, np.float64)
    for p in range(m):
        q = tiles[p]
        nq = n[q]
        n_ok[p] = nq
        half = 0.5 * nq
        c = 0
        for lv in range(256):
            c += hist[q, lv]
            if c >= half:
                L[p] = lv + 1.0
                neg_F[p] = -min(c / nq, (nq - 0.5) / nq)
                break
    return tiles, n_ok, L, neg_F


@numba.njit(cache=True, nogil=True)
def _quiet_tail(hist, tiles, n):
    """(257,) per grey level, the median over the tiles ``tiles`` of ``hist`` of their
    share of pixels at or above it (``n``: those tiles' pixel counts); index 256: 0. The
    median is NumPy's: the middle value, or the mean of the two middle values."""
    m = tiles.size
    acc = np.zeros(m, np.int64)  # pixels at or above the current level, per tile
    vals = np.empty(m, np.float64)
    # The tiles in order of their share, kept by insertion sort: from one level to the next
    # the order barely changes (a general sort per level cost 1 us, 0.25 ms per image).
    order = np.arange(m)
    tail = np.zeros(257, np.float64)
    h = m // 2
    for lv in range(255, -1, -1):
        for q in range(m):
            acc[q] += hist[tiles[q], lv]
            vals[q] = acc[q] / n[q]
        for q in range(1, m):
            o = order[q]
            p = q
            while p > 0 and vals[order[p - 1]] > vals[o]:
                order[p] = order[p - 1]
                p -= 1
            order[p] = o
        lo, hi = vals[order[h - 1]] if m > 1 else 0.0, vals[order[h]]
        tail[lv] = hi if m % 2 else (lo + hi) / 2.0
    return tail


# The level is a function of a tile's integer counts: frames of one dive repeat it (75 of
# 120 simulated images repeated an earlier one's), and this costs 20-30 us of SciPy calls.
@functools.lru_cache(maxsize=1024)
def _fill_db(clip_db: float, floor_db: float) -> float:
    """E[max(0, N + floor_db) | N < clip_db], N = 10 log10(E), E ~ Exp(1): the expected SNR
    (on the clamped scale) of a noise pixel known only to lie under the display floor,
    which sits ``clip_db`` above the noise mean."""
    c = 10.0 ** (clip_db / 10.0)
    lo = 10.0 ** (-floor_db / 10.0)  # below this the clamped value is 0
    p_below = -math.expm1(-c)
    if c <= lo or p_below <= 0.0:
        return 0.0

    # E[(10 log10 E + floor_db) ; lo < E < c] from int ln(x) e^-x dx = -ln(x) e^-x - E1(x).
    def part(x: float) -> float:  # int_0^x (ln t) e^-t dt, minus the constant -gamma
        return -math.log(x) * math.exp(-x) - float(special.exp1(x))

    ln_part = part(c) - part(lo)
    mass = math.exp(-lo) - math.exp(-c)
    val = (10.0 / math.log(10.0)) * ln_part + floor_db * mass
    return max(0.0, val / p_below)


def estimate_noise_floor(
    x: np.ndarray,
    db_per_count: float = 62.0 / 255.0,
    floor_db: float = 4.0,
    tile: int = 64,
    quantile: float = 0.1,
    step: int = 2,
) -> NoiseFloor:
    """Noise floor of a grey-level image ``x`` (n_ranges, n_beams), uint8 or float 0..255.

    ``step`` subsamples rows and beams for the histograms (speckle grains span about a
    resolution cell, so every second pixel loses little). See the module docstring.
    """
    if not (isinstance(db_per_count, int | float) and 0 < db_per_count < math.inf):
        raise FusionError(f"db_per_count: must be a positive number of dB (got {db_per_count!r})")
    if not 0.0 <= quantile <= 1.0:
        raise FusionError(f"noise_quantile: must lie in [0, 1] (got {quantile!r})")
    x = np.asarray(x)
    if x.ndim != 2:
        raise FusionError(f"image: expected a 2-D array, got shape {x.shape}")
    k = 10.0 / db_per_count  # grey levels per decade of power
    if x.size == 0:
        return NoiseFloor(0.0, float(db_per_count), float(floor_db), 0.0, None)
    tile, step = int(tile), int(step)
    n_tc = (x.shape[1] - 1) // step * step // tile + 1
    n_t = ((x.shape[0] - 1) // step * step // tile + 1) * n_tc
    if x.dtype != np.uint8:
        x = np.asarray(x, np.float32)
    hist, vmax = _tile_histograms(x, tile, step, n_tc, n_t)
    if vmax > 255.0:
        raise FusionError(
            "image: gate='noise' models an 8-bit log display (grey levels 0..255) but the "
            f"image reaches {float(vmax):g}; rescale it to 8 bits or use gate='absolute'"
        )
    # The per-tile statistics are compiled (a dozen NumPy calls on (64, 256) arrays cost
    # 0.6 ms per image, ten times the work); the logarithms and the sort stay NumPy's, whose
    # SIMD functions and tie order a compiled copy would not reproduce bit for bit.
    tiles, n, L, a_tiles = _tile_medians(hist, 16)  # a_tiles = -F, then in place:
    np.log1p(a_tiles, out=a_tiles)
    np.negative(a_tiles, out=a_tiles)
    np.log10(a_tiles, out=a_tiles)
    a_tiles = L - k * a_tiles  # L - k log10(-ln(1 - F)); pixels below level L: F n
    # Order statistics without interpolation (np.quantile's overhead is 10x the work here).
    order = np.argsort(a_tiles)
    level = float(a_tiles[order[int(quantile * (order.size - 1))]])
    clip_db = (1.0 - level) * db_per_count  # grey level 1, the first above the floor
    # The quiet tiles' noise tail, as the median over those tiles of each one's share of
    # pixels at or above every level: a tile of the quietest quarter that still holds part
    # of an echo (a buoy, the seabed's edge) would otherwise lift the free-space gate over
    # the echoes themselves (seen: gate 193 on a vertical image with a buoy at 190).
    quiet = order[: max(1, order.size // 4)]
    tail = _quiet_tail(hist, tiles[quiet], n[quiet])
    return NoiseFloor(
        level, float(db_per_count), float(floor_db), _fill_db(clip_db, floor_db), tail
    )


def snr_image(x: np.ndarray, noise: NoiseFloor) -> np.ndarray:
    """The whole image on the SNR scale: ``noise.to_snr(x)``."""
    return noise.to_snr(x)


def detect(
    x: np.ndarray, config, first_return: bool = False, ranges: np.ndarray | None = None
) -> np.ndarray:
    """Bool mask of the gated CFAR detections of a whole grey-level image under ``config``
    (a :class:`~mapper.fusion.FusionConfig`): the features' gate, or with ``first_return``
    the free-space gate. The same decisions :class:`~mapper.fusion.OrthogonalFusion` makes
    inside the overlap, here over the whole image (for inspecting real images). With the
    image's ``ranges`` (m) the near-field blanking applies too."""
    from mapper.fusion.cfar import cfar_detect

    xf = np.asarray(x, dtype=np.float32)
    c = config
    args = (c.detector, c.train, c.guard, c.pfa, None, c.window, c.exact, c.os_rank)
    if c.gate == "noise":
        nf = estimate_noise_floor(
            xf, c.db_per_count, c.snr_floor_db, c.noise_tile, c.noise_quantile
        )
        if first_return:
            gate = nf.first_return_gate(c.first_return_min_snr_db)
        else:
            gate = nf.grey_level(c.min_snr_db)
        det = cfar_detect(nf.to_snr(xf), *args)
    else:
        gate = c.first_return_min_intensity if first_return else c.min_intensity
        det = cfar_detect(xf, *args)
    if gate is not None:
        det &= xf > gate
    if ranges is not None:
        det[: int(np.searchsorted(np.asarray(ranges), c.blanking_m))] = False
    return det
