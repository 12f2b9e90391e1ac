"""CFAR detection on polar sonar images (paper IV-A): CA, SOCA, GOCA and OS.

The window runs along range within each beam (``window="1d"``: ``train // 2`` training and
``guard // 2`` guard cells on each side of the cell under test, as in the authors' code), or
is a 2-D cross (``window="2d"``): four arms, above, below, left and right of a guard box,
each ``train // 2`` deep and as wide as the guard box. Sums come from cumulative sums /
integral images, so the cost is O(pixels) whatever the window.

Groups that fall off the image are left out: a cell near the edge is tested against the
groups that remain, with the factor for that number of groups (one group = cell averaging).

Threshold factors (noise i.i.d. exponential, i.e. square-law, with unit mean):
  * paper (Eq. 5), ``exact=False``: alpha = N (P_fa^(-1/N) - 1), N the cells of the averaged
    set (all cells for CA, one group for SOCA/GOCA);
  * ``exact=True``: the exact P_fa(alpha) = E[exp(-alpha M)], M the min (SOCA) / max (GOCA)
    of the group means, solved with ``scipy.optimize.brentq``; CA's Eq. 5 is already exact.
  * OS: P_fa = N!/(N-k)! Gamma(T+N-k+1)/Gamma(T+N+1) on the k-th smallest training cell.
On 8-bit log-compressed images P_fa is only nominal.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np

from mapper.fusion.config import DETECTORS, WINDOWS, FusionError


def alpha_ca(n_cells: int, pfa: float) -> float:
    """Paper Eq. 5: alpha = N (P_fa^(-1/N) - 1), exact for cell averaging over N cells."""
    return float(n_cells * (pfa ** (-1.0 / n_cells) - 1.0))


@lru_cache(maxsize=256)
def alpha_exact(detector: str, n_groups: int, n_per_group: int, pfa: float) -> float:
    """Exact factor applied to the smallest (SOCA) / largest (GOCA) of ``n_groups`` means."""
    if n_groups == 1 or detector == "ca":
        return alpha_ca(n_groups * n_per_group, pfa)
    # here, not at the top: the fusion workers never solve it (the paper's Eq. 5 is the
    # default) and scipy.stats and scipy.integrate took a third of their start-up
    from scipy import integrate, optimize, stats

    g = stats.gamma(a=n_per_group, scale=1.0 / n_per_group)  # mean of n unit exponentials
    m = n_groups

    if detector == "soca":

        def dens(x: float) -> float:
            return m * g.pdf(x) * g.sf(x) ** (m - 1)
    elif detector == "goca":

        def dens(x: float) -> float:
            return m * g.pdf(x) * g.cdf(x) ** (m - 1)
    else:
        raise FusionError(f"detector: no exact group factor for {detector!r}")

    hi = g.ppf(1 - 1e-12)

    def pfa_of(t: float) -> float:
        return integrate.quad(lambda x: np.exp(-t * x) * dens(x), 0.0, hi, limit=200)[0] - pfa

    return float(optimize.brentq(pfa_of, 1e-9, 1e4, xtol=1e-10))


@lru_cache(maxsize=256)
def alpha_os(n_cells: int, rank: int, pfa: float) -> float:
    """OS-CFAR factor on the ``rank``-th smallest of ``n_cells`` (1-based)."""
    from scipy import optimize, special

    n, k = n_cells, rank

    def log_pfa(t: float) -> float:
        return (
            special.gammaln(n + 1)
            - special.gammaln(n - k + 1)
            + special.gammaln(t + n - k + 1)
            - special.gammaln(t + n + 1)
            - np.log(pfa)
        )

    return float(optimize.brentq(log_pfa, 1e-9, 1e6, xtol=1e-10))


def _group_alpha(detector: str, n_groups: int, n_per: int, pfa: float, exact: bool) -> float:
    if detector == "ca" or n_groups == 1:
        return alpha_ca(n_groups * n_per, pfa)
    if exact:
        return alpha_exact(detector, n_groups, n_per, pfa)
    return alpha_ca(n_per, pfa)  # paper Eq. 5 with N = the cells of one group


def _box_sums(S: np.ndarray, r0, r1, c0, c1) -> np.ndarray:
    """Sums of boxes [r0, r1) x [c0, c1) from an integral image with a zero row/column."""
    return S[r1][:, c1] - S[r0][:, c1] - S[r1][:, c0] + S[r0][:, c0]


def _groups_2d(x: np.ndarray, t: int, g: int) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """The four arms of the cross window (above, below, left, right of the guard box)."""
    n_r, n_b = x.shape
    S = np.zeros((n_r + 1, n_b + 1), dtype=np.float64)
    S[1:, 1:] = x.cumsum(0, dtype=np.float64).cumsum(1)
    i = np.arange(n_r)
    j = np.arange(n_b)

    def cl(a: np.ndarray, n: int) -> np.ndarray:
        return np.clip(a, 0, n)

    # Row/column bounds of each arm (half-open); validity = fully inside the image.
    rows_c = (i - g, i + g + 1)
    cols_c = (j - g, j + g + 1)
    arms = [
        ((i - g - t, i - g), cols_c),  # above (nearer ranges)
        ((i + g + 1, i + g + t + 1), cols_c),  # below (farther ranges)
        (rows_c, (j - g - t, j - g)),  # left
        (rows_c, (j + g + 1, j + g + t + 1)),  # right
    ]
    sums, valid = [], []
    for (r0, r1), (c0, c1) in arms:
        ok = (r0[:, None] >= 0) & (r1[:, None] <= n_r) & (c0[None, :] >= 0) & (c1[None, :] <= n_b)
        s = _box_sums(S, cl(r0, n_r), cl(r1, n_r), cl(c0, n_b), cl(c1, n_b))
        sums.append(s.astype(np.float32))
        valid.append(ok)
    return sums, valid, t * (2 * g + 1)


def cfar_threshold(
    image: np.ndarray,
    detector: str = "soca",
    train: int = 20,
    guard: int = 10,
    pfa: float = 0.2,
    window: str = "1d",
    exact: bool = False,
    os_rank: float = 0.75,
) -> np.ndarray:
    """Per-pixel CFAR threshold beta = alpha * mu (paper Eq. 6); +inf where untestable."""
    x = _check_image(image)
    _check_params(detector, window, train, guard, pfa)
    t, g = int(train) // 2, int(guard) // 2
    if x.size == 0:
        return np.full(x.shape, np.inf, np.float32)
    if detector == "os":
        if window != "1d":
            raise FusionError("window: OS-CFAR supports the 1-D window only")
        return _os_threshold(x, t, g, pfa, os_rank)
    if window == "1d":
        return _threshold_1d(x, detector, t, g, pfa, exact)
    return _threshold_2d(x, detector, t, g, pfa, exact)


def _check_params(detector: str, window: str, train: int, guard: int, pfa: float) -> None:
    if detector not in DETECTORS:
        raise FusionError(f"detector: must be one of {list(DETECTORS)} (got {detector!r})")
    if window not in WINDOWS:
        raise FusionError(f"window: must be one of {list(WINDOWS)} (got {window!r})")
    if not isinstance(train, int | np.integer) or train < 2 or train % 2:
        raise FusionError(f"train: must be an even integer >= 2 (got {train!r})")
    if not isinstance(guard, int | np.integer) or guard < 0:
        raise FusionError(f"guard: must be an integer >= 0 (got {guard!r})")
    if not 0.0 < pfa < 1.0:
        raise FusionError(f"pfa: must lie in (0, 1) (got {pfa!r})")


def _threshold_2d(x: np.ndarray, detector: str, t: int, g: int, pfa: float, exact: bool):
    sums, valid, n_per = _groups_2d(x, t, g)
    count = np.zeros(x.shape, np.intp)
    for v in valid:
        count += v
    n_groups = len(sums)
    alphas = np.array(
        [np.inf] + [_group_alpha(detector, m, n_per, pfa, exact) for m in range(1, n_groups + 1)],
        dtype=np.float32,
    )
    if detector == "ca":
        total = sum(np.where(v, s, 0) for s, v in zip(sums, valid, strict=True))
        mu = total / (np.maximum(count, 1) * n_per)
    elif detector == "soca":
        mu = np.minimum.reduce([np.where(v, s, np.inf) for s, v in zip(sums, valid, strict=True)])
        mu = mu / n_per
    else:  # goca
        mu = np.maximum.reduce([np.where(v, s, -np.inf) for s, v in zip(sums, valid, strict=True)])
        mu = mu / n_per
    mu[count == 0] = 1.0
    beta = alphas[count] * mu
    return beta.astype(np.float32, copy=False)


def _threshold_1d(
    x: np.ndarray, detector: str, t: int, g: int, pfa: float, exact: bool
) -> np.ndarray:
    """1-D window along range: interior rows use both groups, edge rows the one left."""
    n_r = x.shape[0]
    S = np.zeros((n_r + 1,) + x.shape[1:], dtype=np.float32)
    np.cumsum(x, axis=0, out=S[1:])
    beta = np.full(x.shape, np.inf, np.float32)
    a1 = np.float32(_group_alpha(detector, 1, t, pfa, exact) / t)
    a2 = np.float32(_group_alpha(detector, 2, t, pfa, exact) / (t if detector != "ca" else 2 * t))
    a, b = g + t, n_r - g - t  # rows with both groups inside the image: [a, b)
    if b > a:
        lead = S[t : b - g] - S[: b - g - t]  # rows a..b-1
        lag = S[a + g + t + 1 : n_r + 1] - S[a + g + 1 : n_r - t + 1]
        if detector == "ca":
            np.add(lead, lag, out=lead)
        elif detector == "soca":
            np.minimum(lead, lag, out=lead)
        else:
            np.maximum(lead, lag, out=lead)
        np.multiply(lead, a2, out=beta[a:b])
    # Edge rows: only the lagging group (near range) or only the leading group (far range).
    top = np.arange(0, min(a, n_r))
    top = top[top + g + t + 1 <= n_r]
    if top.size:
        beta[top] = a1 * (S[top + g + t + 1] - S[top + g + 1])
    bot = np.arange(max(b, a, 0), n_r)
    bot = bot[bot - g - t >= 0]
    if bot.size:
        beta[bot] = a1 * (S[bot - g] - S[bot - g - t])
    return beta


def _os_threshold(x: np.ndarray, t: int, g: int, pfa: float, rank_frac: float) -> np.ndarray:
    n_r = x.shape[0]
    n = 2 * t
    k = min(n, max(1, int(round(rank_frac * n))))
    alpha = alpha_os(n, k, pfa)
    w = 2 * (g + t) + 1
    out = np.full(x.shape, np.inf, np.float32)
    if n_r < w:
        return out
    win = np.lib.stride_tricks.sliding_window_view(x, w, axis=0)  # (n_r-w+1, n_b, w)
    idx = np.r_[0:t, t + 2 * g + 1 : w]
    cells = win[..., idx]
    kth = np.partition(cells, k - 1, axis=-1)[..., k - 1]
    out[g + t : n_r - g - t] = alpha * kth
    return out


def _check_image(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.ndim != 2:
        raise FusionError(
            f"image: expected a 2-D array (n_ranges, n_beams), got "
            f"{getattr(image, 'shape', type(image).__name__)}"
        )
    if image.dtype == np.uint8:
        return image.astype(np.float32)
    if image.dtype.kind != "f":
        raise FusionError(f"image: dtype must be uint8 or float, got {image.dtype}")
    x = image.astype(np.float32, copy=False)
    if not np.isfinite(x).all():
        raise FusionError("image: contains NaN or inf; clean the image first")
    return x


def cfar_detect(
    image: np.ndarray,
    detector: str = "soca",
    train: int = 20,
    guard: int = 10,
    pfa: float = 0.2,
    min_intensity: float | None = None,
    window: str = "1d",
    exact: bool = False,
    os_rank: float = 0.75,
) -> np.ndarray:
    """CFAR detections of a polar image ``(n_ranges, n_beams)``: a bool mask.

    A pixel is a detection if it exceeds alpha times the noise estimate of its training
    cells (and ``min_intensity``, when given, in raw image units).
    """
    x = _check_image(image)
    if min_intensity is not None and window == "1d" and detector in ("ca", "soca", "goca"):
        # Only pixels above the gate can be detections: test just those (same result as
        # the dense path, far less work when the gate removes most of the image).
        _check_params(detector, window, train, guard, pfa)
        return _detect_gated_1d(x, detector, int(train) // 2, int(guard) // 2, pfa, exact,
                                float(min_intensity))  # fmt: skip
    beta = cfar_threshold(x, detector, train, guard, pfa, window, exact, os_rank)
    det = x > beta
    if min_intensity is not None:
        det &= x > min_intensity
    return det


def _detect_gated_1d(
    x: np.ndarray, detector: str, t: int, g: int, pfa: float, exact: bool, gate: float
) -> np.ndarray:
    n_r = x.shape[0]
    det = np.zeros(x.shape, bool)
    flat = np.flatnonzero(x > gate)
    if flat.size == 0:
        return det
    rows, cols = np.divmod(flat, x.shape[1])
    S = np.zeros((n_r + 1,) + x.shape[1:], dtype=np.float32)
    np.cumsum(x, axis=0, out=S[1:])
    has_lead = rows - g - t >= 0
    has_lag = rows + g + t + 1 <= n_r
    i_lead0 = np.where(has_lead, rows - g - t, 0)
    i_lead1 = np.where(has_lead, rows - g, 0)
    i_lag0 = np.where(has_lag, rows + g + 1, 0)
    i_lag1 = np.where(has_lag, rows + g + t + 1, 0)
    lead = S[i_lead1, cols] - S[i_lead0, cols]
    lag = S[i_lag1, cols] - S[i_lag0, cols]
    a1 = _group_alpha(detector, 1, t, pfa, exact) / t
    a2 = _group_alpha(detector, 2, t, pfa, exact) / (t if detector != "ca" else 2 * t)
    both = has_lead & has_lag
    if detector == "ca":
        mu2 = lead + lag
    elif detector == "soca":
        mu2 = np.minimum(lead, lag)
    else:
        mu2 = np.maximum(lead, lag)
    beta = np.where(both, a2 * mu2, a1 * np.where(has_lead, lead, lag))
    beta = np.where(has_lead | has_lag, beta, np.inf)
    hit = x[rows, cols] > beta
    det[rows[hit], cols[hit]] = True
    return det


def cfar_test_pixels(
    x: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    detector: str = "soca",
    train: int = 20,
    guard: int = 10,
    pfa: float = 0.2,
    exact: bool = False,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """1-D CFAR decision (bool, one per pixel) at the pixels ``(rows, cols)`` of ``x`` only.

    The training sums are gathered directly (``train`` cells per pixel), so testing a few
    thousand candidate pixels costs far less than a pass over the whole image. Same
    decision as :func:`cfar_detect` with ``window="1d"`` at those pixels. ``transform``
    (elementwise, e.g. :meth:`mapper.fusion.gates.NoiseFloor.to_snr`) is applied to the
    gathered cells only: the decision is that of the dense detector on ``transform(x)``
    without transforming the whole image.
    """
    _check_params(detector, "1d", train, guard, pfa)
    if detector == "os":
        raise FusionError("detector: cfar_test_pixels supports ca, soca and goca")
    t, g = int(train) // 2, int(guard) // 2
    n_r = x.shape[0]
    rows = np.asarray(rows, np.intp)
    cols = np.asarray(cols, np.intp)
    if rows.size == 0:
        return np.zeros(0, bool)
    has_lead = rows - g - t >= 0
    has_lag = rows + g + t + 1 <= n_r
    off = np.arange(1, t + 1)
    lead_r = np.clip(rows[:, None] - g - off[None, :], 0, n_r - 1)
    lag_r = np.clip(rows[:, None] + g + off[None, :], 0, n_r - 1)
    c2 = cols[:, None]
    f = (lambda v: v) if transform is None else transform
    lead = f(x[lead_r, c2]).sum(axis=1, dtype=np.float32)
    lag = f(x[lag_r, c2]).sum(axis=1, dtype=np.float32)
    a1 = _group_alpha(detector, 1, t, pfa, exact) / t
    a2 = _group_alpha(detector, 2, t, pfa, exact) / (t if detector != "ca" else 2 * t)
    if detector == "ca":
        mu2 = lead + lag
    elif detector == "soca":
        mu2 = np.minimum(lead, lag)
    else:
        mu2 = np.maximum(lead, lag)
    beta = np.where(has_lead & has_lag, a2 * mu2, a1 * np.where(has_lead, lead, lag))
    beta = np.where(has_lead | has_lag, beta, np.inf)
    return f(x[rows, cols]) > beta


def first_detections(
    x: np.ndarray,
    gate: float,
    detector: str = "soca",
    train: int = 20,
    guard: int = 10,
    pfa: float = 0.2,
    exact: bool = False,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """(n_beams,) row of each beam's first gated 1-D CFAR detection; -1 where none.

    Tests each beam's candidates (pixels above ``gate``, in the units of ``x``) nearest
    first, all beams at once, moving a beam to its next candidate only when the current one
    fails: the same answer as the first True of :func:`cfar_detect` per column, without
    testing every pixel. With ``transform`` (monotone, elementwise) the CFAR runs on
    ``transform(x)`` while ``gate`` stays in the units of ``x``.
    """
    n_r, n_b = x.shape
    out = np.full(n_b, -1, np.intp)
    if n_r == 0:
        return out
    cand = x > gate
    cols = np.flatnonzero(cand.any(axis=0))
    for _ in range(3):  # most beams end at their first or second candidate
        if not cols.size:
            return out
        rows = cand[:, cols].argmax(axis=0)  # each remaining beam's nearest untested one
        ok = cfar_test_pixels(x, rows, cols, detector, train, guard, pfa, exact, transform)
        out[cols[ok]] = rows[ok]
        cols, rows = cols[~ok], rows[~ok]
        cand[rows, cols] = False
        cols = cols[cand[:, cols].any(axis=0)]
    if cols.size:  # the stubborn rest: the dense detector on those beams only
        sub = x[:, cols] if transform is None else transform(x[:, cols])
        det = (sub > cfar_threshold(sub, detector, train, guard, pfa, "1d", exact)) & cand[:, cols]
        hit = det.any(axis=0)
        out[cols[hit]] = det.argmax(axis=0)[hit]
    return out
