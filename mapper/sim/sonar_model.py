"""Imaging-sonar image formation (numpy): a polar intensity image and per-pixel truth.

For one ping of a sonar at ``T_map_sonar`` the model does, per beam (one azimuth per beam):

1. Cast ``n_elevation_rays`` sub-rays across the vertical aperture and keep each ray's
   first hit on the analytic scene (so objects shadow what lies behind them). Lines
   thinner than the ray spacing (mooring lines, chains) are not ray traced, which would
   alias them away between rays, but seen through each ray's footprint with the fraction
   of it they cover, on top of the surface behind them (see :func:`clean_energy`).
2. Give each hit the energy ``reflectivity * cos(incidence)^m * b(phi) * dphi``, times the
   two-way spreading ``r^-spreading_exponent`` and absorption ``10^(-2 alpha r / 10)``,
   times the time-varied gain ``r^tvg_exponent * 10^(2 alpha_tvg r / 10)``. ``b`` is the
   two-way elevation beam pattern (Gaussian, ``elevation_edge_db`` down at the aperture
   edge). With ``m = 1`` this is Lambert's law per unit solid angle: the backscatter
   ``mu cos^2`` per unit area times the ``1 / cos`` area a ray's solid angle intercepts.
3. Consecutive sub-rays that hit the same surface without a jump bound a surface strip;
   its energy is spread uniformly over the range bins between their ranges, and SUMMED per
   (range bin, beam) cell. Surfaces facing the sonar compress many elevations into few
   bins and shine (bright leading edges); surfaces at grazing incidence spread thin.
4. Optionally (``ghost_probability`` per ping) add a multipath ghost: a fainter copy of
   the returns of a sector of beams, delayed by an extra path (a second return).
5. Speckle and blur, coherently: each cell holds a complex Gaussian scatterer amplitude of
   its energy; the amplitudes are blurred by the amplitude point-spread function along
   range (the pulse) and across beams (the azimuth beam pattern), together with complex
   Gaussian receiver noise (a Rayleigh-amplitude floor), and the square-law detector
   gives the power. Speckle is then fully developed (exponential, i.e. Gamma(L, 1/L) with
   L = ``speckle_looks`` looks averaged) with grains the size of a resolution cell. Weak
   wide azimuth sidelobes are added incoherently.
6. Log-compress to dB and quantise to uint8.

Per-pixel truth is the elevation (sonar frame, up positive) and surface id of the
strongest noise-free contribution to each cell, NaN / -1 where no surface returns.
Frames: the sonar frame has x along the boresight, y to port, z up; bearing theta about z
(positive to port), elevation phi towards +z (paper Eq. 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from mapper.errors import MapperError
from mapper.rig import SonarConfig
from mapper.sim.scenes import Capsule, Cylinder
from mapper.sonar import PolarImage


class SimError(MapperError, ValueError):
    """A simulator argument is invalid."""


def water_absorption_db_per_m(frequency_hz: float) -> float:
    """Absorption of sound in fresh water, dB/m: about 0.22 dB/m at 1 MHz, growing with f^2
    (viscous absorption; 0.12 dB/m at 750 kHz, 0.32 dB/m at 1.2 MHz)."""
    return 0.22 * (frequency_hz / 1e6) ** 2


@dataclass(frozen=True)
class ImageModel:
    """Parameters of the image model; defaults are physically sensible for the Oculus
    M750d / M1200d in wide mode. Energies are relative to a normal-incidence surface of
    reflectivity 1 filling the whole vertical aperture in one range bin (0 dB)."""

    n_elevation_rays: int = 64  # sub-rays across the vertical aperture per beam
    elevation_edge_db: float = 3.0  # two-way beam pattern loss at the aperture edge
    incidence_exponent: float = 1.0  # m in cos(incidence)^m (Lambert per solid angle)
    spreading_exponent: float = 2.0  # two-way spreading of an area target, r^-2
    absorption_db_per_m: float | None = None  # None: from the sonar frequency
    tvg_exponent: float = 2.0  # time-varied gain r^k ...
    tvg_absorption_fraction: float = 1.0  # ... and this fraction of absorption undone
    reference_range_m: float = 1.0  # range at which spreading and TVG are unity
    jump_factor: float = 40.0  # consecutive sub-rays further apart than this x r dphi: a jump
    range_blur_m: float = 0.01  # range point-spread sigma (pulse length), m
    beamwidth_rad: float = float(np.deg2rad(1.0))  # azimuth -3 dB width at 750 kHz
    reference_frequency_hz: float = 750e3  # beamwidth scales with 1 / frequency
    sidelobe_level: float = 0.004  # energy fraction in the wide azimuth sidelobes
    sidelobe_width_rad: float = float(np.deg2rad(3.0))  # their sigma
    speckle_looks: int = 1  # independent coherent looks averaged: Gamma(L, 1/L) speckle
    floor_texture: float = 0.6  # log-amplitude of the fixed reflectivity texture of floors
    noise_floor: float = 10 ** (-58 / 10)  # mean power of receiver noise (Rayleigh amplitude)
    ghost_probability: float = 0.1  # chance per ping of a multipath ghost
    ghost_gain: tuple[float, float] = (0.05, 0.25)  # its energy relative to the direct path
    ghost_extra_path_m: tuple[float, float] = (0.4, 2.0)  # its extra range
    ghost_sector: tuple[float, float] = (0.15, 0.5)  # fraction of the beams it covers
    db_min: float = -62.0  # dB mapped to 0
    db_max: float = 0.0  # dB mapped to 255
    # The operator's display settings, recorded in each ping: a gain (dB) added to every
    # cell before the dB window, and a gamma on the normalised level (1 = linear in dB;
    # the Oculus "gamma correction" byte 127 is about 0.5). Detection must not depend on them.
    display_gain_db: float = 0.0
    display_gamma: float = 1.0

    def __post_init__(self) -> None:
        if self.n_elevation_rays < 2:
            raise SimError(f"n_elevation_rays: must be >= 2 (got {self.n_elevation_rays})")
        if not self.db_max > self.db_min:
            raise SimError("db_max: must exceed db_min")
        if int(self.speckle_looks) != self.speckle_looks or self.speckle_looks < 1:
            raise SimError(f"speckle_looks: must be an integer >= 1 (got {self.speckle_looks})")
        if not (math.isfinite(self.display_gain_db) and -40.0 <= self.display_gain_db <= 40.0):
            raise SimError(f"display_gain_db: must be in [-40, 40] dB (got {self.display_gain_db})")
        if not (math.isfinite(self.display_gamma) and 0.1 <= self.display_gamma <= 10.0):
            raise SimError(f"display_gamma: must be in [0.1, 10] (got {self.display_gamma})")
        if not 0.0 <= self.ghost_probability <= 1.0:
            raise SimError(f"ghost_probability: must be in [0, 1] (got {self.ghost_probability})")


@dataclass(frozen=True)
class PixelTruth:
    """Per-pixel ground truth of one image: ``elevation`` (n_ranges, n_beams) float32 rad in
    the imaging sonar's own frame (towards its +z; NaN where no surface returns) and
    ``surface_id`` int16 (the scene primitive; -1 where none), from the strongest
    noise-free contribution to each cell.

    For the horizontal sonar this is the unmeasured elevation (up positive). For the
    vertical sonar (rolled +90 deg about x, so its +z is the body's -y) it is the angle
    out of its fan towards starboard, i.e. about minus the horizontal sonar's bearing.
    ``spherical_to_cartesian(ranges[i], bearings[j], elevation[i, j])`` is the surface
    point in that sonar's frame."""

    elevation: np.ndarray
    surface_id: np.ndarray


def _check_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise SimError(f"T_map_sonar: expected a finite 4x4 transform, got shape {T.shape}")
    return T


def elevation_angles(sonar: SonarConfig, model: ImageModel) -> np.ndarray:
    """Sub-ray elevations (rad), uniform across the vertical aperture, edges included."""
    half = sonar.vertical_aperture_rad / 2
    return np.linspace(-half, half, model.n_elevation_rays)


_TEXTURE_N = 10
_TEXTURE_RNG = np.random.default_rng(20200401)
_TEXTURE_K = _TEXTURE_RNG.normal(size=(_TEXTURE_N, 3))
_TEXTURE_K *= (
    2
    * np.pi
    / np.geomspace(0.25, 4.0, _TEXTURE_N)[:, None]
    / np.linalg.norm(_TEXTURE_K, axis=1)[:, None]
)
_TEXTURE_PHASE = _TEXTURE_RNG.uniform(0, 2 * np.pi, _TEXTURE_N)


def surface_texture(points: np.ndarray, sigma: float) -> np.ndarray:
    """Fixed, smooth reflectivity texture of sediment (floors, walls) at map points (N, 3):
    log-normal with log-amplitude ``sigma`` and unit mean, features 0.25-4 m across. The
    same place always looks the same, from any pose."""
    # float32 and no BLAS call (BLAS threads stall on a busy machine); phase error < 1e-4.
    arg = np.einsum("ni,ki->nk", points.astype(np.float32), _TEXTURE_K.astype(np.float32))
    arg += _TEXTURE_PHASE.astype(np.float32)
    g = np.sin(arg).sum(axis=1, dtype=np.float64) * np.sqrt(2.0 / _TEXTURE_N)
    return np.exp(sigma * g - 0.5 * sigma**2)


# Thin lines (see clean_energy): below this sine of the angle between a line and a ray the
# line is seen nearly end-on, its footprint band is ill-defined, and the ray meets the true
# solid instead.
_THIN_MIN_SIN = 0.1


@dataclass(frozen=True)
class _ThinLine:
    """A line thinner than the ray spacing: primitive ``index``, axis from ``a`` (m, map
    frame) along the unit ``u`` for ``length`` m, ``radius`` m."""

    index: int
    a: np.ndarray
    u: np.ndarray
    length: float
    radius: float


def _thin_lines(scene, limit_m: float) -> list[_ThinLine]:
    """The scene's lines (capsules, vertical cylinders taller than wide) whose diameter is
    below ``limit_m``: the largest ray spacing at the farthest range, i.e. lines that
    somewhere in the image fall between rays."""
    out = []
    for i, p in enumerate(scene.primitives):
        if isinstance(p, Capsule):
            a, b = np.asarray(p.a, float), np.asarray(p.b, float)
        elif isinstance(p, Cylinder) and p.z_max - p.z_min > 2 * p.radius:
            a = np.array([p.center_xy[0], p.center_xy[1], p.z_min])
            b = np.array([p.center_xy[0], p.center_xy[1], p.z_max])
        else:
            continue
        length = float(np.linalg.norm(b - a))
        if length > 0 and 2 * p.radius < limit_m:
            out.append(_ThinLine(i, a, (b - a) / length, length, float(p.radius)))
    return out


def _incidence_mean(m: float) -> float:
    """Mean of ``cos(incidence)^m`` over the width of a cylinder seen broadside:
    ``int_0^1 (1 - x^2)^(m/2) dx`` (pi/4 for Lambert's m = 1)."""
    return math.sqrt(math.pi) * math.gamma(m / 2 + 1) / (2 * math.gamma(m / 2 + 1.5))


def _thin_hits(
    lines: list[_ThinLine],
    T: np.ndarray,
    d_s: np.ndarray,
    theta: np.ndarray,
    phi: np.ndarray,
    r_max: float,
) -> tuple[dict[str, np.ndarray], list[tuple[_ThinLine, np.ndarray]]]:
    """Footprint hits of the thin ``lines`` for the rays ``d_s`` ((n_k * n_b, 3), sonar
    frame, sub-ray k major; bearings ``theta`` (n_b,), elevations ``phi`` (n_k,), rad).

    Returns per ray the nearest line's hit: ``t`` (m, inf where none), covered fraction
    ``f``, sine ``s`` of the line-ray angle, truth elevation ``phi`` (rad, the line's axis),
    primitive ``id`` (-1 where none), the axis point ``q`` nearest the ray (m, sonar frame)
    and the line's ``radius`` (m); and, per line, the rays that see it nearly end-on and
    must meet its true solid instead."""
    n = d_s.shape[0]
    n_b = len(theta)
    dtheta, dphi = float(theta[1] - theta[0]), float(phi[1] - phi[0])
    out = {
        "t": np.full(n, np.inf),
        "f": np.zeros(n),
        "s": np.zeros(n),
        "phi": np.zeros(n),
        "id": np.full(n, -1, dtype=np.int64),
        "q": np.zeros((n, 3)),
        "radius": np.zeros(n),
    }
    end_on = []
    R, o = T[:3, :3], T[:3, 3]
    half = float(phi[-1])
    for line in lines:
        # Everything in the sonar frame, relative to the sonar (rays start at 0).
        a = (line.a - o) @ R
        u = line.u @ R
        mid = a + 0.5 * line.length * u
        # Cull: a ray can see the line only if it passes within the line's half length,
        # radius and widest footprint band (< (dtheta + dphi) r / 2, see below) of its
        # middle.
        reach = 0.5 * line.length + line.radius + 0.5 * (dtheta + dphi) * r_max
        tm = d_s @ mid
        miss2 = mid @ mid - np.where(tm > 0, tm * tm, 0.0)
        idx = np.flatnonzero(miss2 <= reach * reach)
        if idx.size == 0:
            continue
        d = d_s[idx]
        # Closest points of the ray t d and the axis a + y u (both unit directions).
        b = d @ u
        s2 = 1.0 - b * b
        near_end_on = s2 < _THIN_MIN_SIN**2
        if near_end_on.any():
            end_on.append((line, idx[near_end_on]))
        keep = ~near_end_on
        idx, d, b, s2 = idx[keep], d[keep], b[keep], s2[keep]
        da = d @ a
        ua = float(u @ a)
        t_c = (da - b * ua) / s2
        y = (b * da - ua) / s2
        gap = t_c[:, None] * d - (a + y[:, None] * u)
        delta2 = np.einsum("ij,ij->i", gap, gap)
        s = np.sqrt(s2)
        # The signed offset of the ray from the axis, across the line's image.
        across = np.einsum("ij,ij->i", gap, np.cross(d, u)) / s
        # The ray's footprint at the line: a rectangle of the beam spacing across bearing
        # by the sub-ray spacing across elevation; its width across the line's image is
        # the band of rays whose footprints the line crosses.
        k, j = idx // n_b, idx % n_b
        th, ph = theta[j], phi[k]
        cth, sth, cph, sph = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
        u_th = -sth * u[0] + cth * u[1]
        u_ph = -sph * (cth * u[0] + sth * u[1]) + cph * u[2]
        # Angles (rad): neighbouring beams at elevation ph are this far apart.
        beam_gap = 2 * np.arcsin(cph * np.sin(0.5 * dtheta))
        width = (beam_gap * np.abs(u_ph) + dphi * np.abs(u_th)) / s
        with np.errstate(invalid="ignore", divide="ignore"):
            band = np.maximum(np.ceil(2 * line.radius / (t_c * width)), 1.0) * width
            # Within the true silhouette the ray enters the cylinder; beside it, it passes
            # the line at its closest approach.
            t_hit = t_c - np.sqrt(np.maximum(line.radius**2 - delta2, 0.0)) / s
            # The band is half open, in angle: a line exactly between two rays (a
            # symmetric scene) goes to one of them; rounding to 1e-6 of the band makes
            # their rounding (and second-order perspective) errors agree.
            c = np.round(np.arctan2(across, t_c) / band, 6)
        sees = (
            (t_c > 0)
            & (y >= 0)
            & (y <= line.length)
            & (c >= -0.5)
            & (c < 0.5)
            & (t_hit > 1e-6)
            & (t_hit <= r_max)
        )
        sel = idx[sees]
        nearer = t_hit[sees] < out["t"][sel]
        sel = sel[nearer]
        pick = np.flatnonzero(sees)[nearer]
        q = a + y[pick, None] * u
        out["t"][sel] = t_hit[pick]
        out["f"][sel] = 2 * line.radius / (t_c[pick] * band[pick])
        out["s"][sel] = s[pick]
        out["phi"][sel] = np.clip(np.arcsin(q[:, 2] / np.linalg.norm(q, axis=1)), -half, half)
        out["id"][sel] = line.index
        out["q"][sel] = q
        out["radius"][sel] = line.radius
    return out, end_on


def _pieces(
    t: np.ndarray,
    ids: np.ndarray,
    hit: np.ndarray,
    e: np.ndarray,
    phis: np.ndarray,
    dphi: float,
    res: float,
    jump_factor: float,
) -> tuple[np.ndarray, ...]:
    """Step 3 for one layer of hits ((n_k, n_b) ranges ``t`` m, ``ids``, ``hit``, energies
    ``e`` and truth elevations ``phis`` rad): the strips between consecutive sub-rays on the
    same surface and the isolated halves, as (range_lo, range_hi (m), elevation_lo,
    elevation_hi, energy, beam, surface id) per piece."""
    n_k, n_b = t.shape
    jump = jump_factor * np.fmax(t[:-1], t[1:]) * dphi + 2 * res
    with np.errstate(invalid="ignore"):
        seg = hit[:-1] & hit[1:] & (ids[:-1] == ids[1:]) & (np.abs(t[1:] - t[:-1]) <= jump)
    # A sub-ray's energy goes half to each neighbouring strip (the trapezoid rule across
    # the aperture); a half whose strip is broken (another surface, a jump, a miss) stays
    # at the sub-ray's own range. Halves beyond the aperture edges do not exist.
    no_left = np.vstack([np.zeros((1, n_b), bool), ~seg])
    no_right = np.vstack([~seg, np.zeros((1, n_b), bool)])
    point_e = 0.5 * e * (no_left.astype(float) + no_right)
    beams = np.broadcast_to(np.arange(n_b), (n_k, n_b))
    kk, bb = np.nonzero(seg)
    ta, tb = t[kk, bb], t[kk + 1, bb]
    swap = tb < ta
    pa, pb = phis[kk, bb], phis[kk + 1, bb]
    pk, bk = np.nonzero(hit & (point_e > 0))
    return (
        np.concatenate([np.where(swap, tb, ta), t[pk, bk]]),
        np.concatenate([np.where(swap, ta, tb), t[pk, bk]]),
        np.concatenate([np.where(swap, pb, pa), phis[pk, bk]]),
        np.concatenate([np.where(swap, pa, pb), phis[pk, bk]]),
        np.concatenate([0.5 * (e[kk, bb] + e[kk + 1, bb]), point_e[pk, bk]]),
        np.concatenate([bb, beams[pk, bk]]),
        np.concatenate([ids[kk, bb], ids[pk, bk]]),
    )


def clean_energy(
    scene,
    T_map_sonar: np.ndarray,
    sonar: SonarConfig,
    model: ImageModel = ImageModel(),
    truth: bool = True,
) -> tuple[np.ndarray, PixelTruth | None]:
    """Noise-free energy image (n_ranges, n_beams) float64 (1 = the 0 dB reference) and the
    per-pixel truth (None if ``truth`` is False): steps 1-3 of the module docstring.

    Thin lines. A ray stands for its footprint: the beam spacing ``dtheta`` across bearing
    by the sub-ray spacing ``dphi`` across elevation. A mooring line thinner than that
    (2 cm at 7 m against 3.1 x 3.9 cm) would be hit by a ray or not depending on where it
    falls on the ray grid, and vanish from whole beams; a real beam integrates its whole
    footprint and returns the area the line presents. So lines (capsules, vertical
    cylinders) thinner than the largest ray spacing at the farthest range are not ray
    traced but seen through their footprint: a ray sees a line when the line crosses its
    footprint, i.e. when the ray passes within half the band width ``w`` of the line's axis,
    ``w`` being the footprint's extent across the line's image,
    ``r (cos(phi) dtheta |u_phi| + dphi |u_theta|) / sin(line, ray)`` (``u`` the line's
    direction), made an integer multiple of itself no narrower than the line. A line's
    image crosses one footprint per row (or column) of the ray grid, so the number of rays
    that see it does not depend on where it falls (exactly so for lines along a grid axis,
    to one footprint per line otherwise). Each such ray carries the covered fraction
    ``f = 2 radius / w`` of the energy of a surface filling it, with the incidence averaged
    over the cylinder's width (``sin(line, ray)^m`` times :func:`_incidence_mean`): the
    expected energy is that of ray tracing the true line, without its aliasing. Adaptive
    supersampling would also fix it but costs rays in proportion to the line's length and
    still aliases for lines thinner than the supersampled spacing.

    Shadows: the line hides the fraction ``f`` of the footprint, so the surface a band ray
    meets behind it (the first hit of the scene without thin lines) keeps ``1 - f`` of its
    energy, rather than the whole band casting a full shadow. The line is hidden when the
    sight line to its axis (not the band ray, which passes up to half a footprint beside
    it) meets another surface first: a line inside a buoy is hidden, a chain lying on a
    seabed at grazing incidence is not; a surface the band ray meets in front of the line
    then stays whole. Only the nearest line per ray counts.

    Limits: lines seen within 6 deg of end-on (a disc, not a line) are ray traced as they
    are; the band covers the axis segment, not the capsule's end caps (< pi r / 2L of a
    line's area). The truth of a line's pixel is its axis's elevation, so it lies on the
    line to within half a beam spacing across bearing. Scenes without thin lines, and
    rays away from them, render exactly as before (bit for bit): the 9 cm piling is
    thicker than any ray spacing within 10 m.
    """
    T = _check_pose(T_map_sonar)
    theta = sonar.bearings
    phi = elevation_angles(sonar, model)
    n_b, n_k, n_r = len(theta), len(phi), sonar.n_ranges
    res = sonar.range_resolution_m
    dphi = float(phi[1] - phi[0])
    # Ray directions (n_k, n_b, 3) in the sonar frame, then the map frame.
    cp, sp = np.cos(phi)[:, None], np.sin(phi)[:, None]
    d_s = np.stack(
        [cp * np.cos(theta)[None], cp * np.sin(theta)[None], np.broadcast_to(sp, (n_k, n_b))],
        axis=-1,
    ).reshape(-1, 3)
    d_m = d_s @ T[:3, :3].T
    o_m = np.broadcast_to(T[:3, 3], d_m.shape)
    r_max = sonar.ranges[-1] + res
    dtheta = float(theta[1] - theta[0]) if n_b > 1 else 0.0
    lines = _thin_lines(scene, max(dtheta, dphi) * r_max) if n_b > 1 else []
    if lines:
        t, normals, ids = scene.intersect(o_m, d_m, skip=[ln.index for ln in lines])
        thin, end_on = _thin_hits(lines, T, d_s, theta, phi, r_max)
        for line, sel in end_on:
            prim = scene.primitives[line.index]
            t_true = prim.intersect(o_m[sel], d_m[sel])
            front = t_true < t[sel]
            sel, t_true = sel[front], t_true[front]
            t[sel], ids[sel] = t_true, line.index
            normals[sel] = prim.normal_at(o_m[sel] + t_true[:, None] * d_m[sel])
    else:
        t, normals, ids = scene.intersect(o_m, d_m)
    hit = (ids >= 0) & (t <= r_max)
    # Energy per sub-ray.
    cos_inc = np.clip(-np.einsum("ij,ij->i", normals, d_m), 0.0, 1.0)
    refl = np.asarray(scene.reflectivity, dtype=np.float64)
    alpha = (
        model.absorption_db_per_m
        if model.absorption_db_per_m is not None
        else water_absorption_db_per_m(sonar.frequency_hz)
    )

    def range_gain(r: np.ndarray) -> np.ndarray:
        # Two-way spreading with the TVG, and the part of absorption the TVG leaves.
        spread = (r / model.reference_range_m) ** (model.tvg_exponent - model.spreading_exponent)
        return spread * 10 ** (-2 * alpha * (1 - model.tvg_absorption_fraction) * r / 10)

    rr = np.where(hit, t, 1.0) / model.reference_range_m
    gain_db = -2 * alpha * (1 - model.tvg_absorption_fraction) * np.where(hit, t, 0.0)
    spread = rr ** (model.tvg_exponent - model.spreading_exponent)
    half = sonar.vertical_aperture_rad / 2
    k_pat = (model.elevation_edge_db / 10 * np.log(10)) / half**2
    pattern = np.exp(-k_pat * phi**2)
    e_ref = float((pattern.sum() - 0.5 * (pattern[0] + pattern[-1])) * dphi)  # trapezoid
    e = np.zeros(t.shape)
    tex = np.ones(int(hit.sum()))
    if model.floor_texture > 0:
        bg = ~np.asarray([p.structure for p in scene.primitives])[ids[hit]]
        pts = o_m[hit][bg] + t[hit][bg, None] * d_m[hit][bg]
        tex[bg] = surface_texture(pts, model.floor_texture)
    e[hit] = (
        tex
        * refl[ids[hit]]
        * cos_inc[hit] ** model.incidence_exponent
        * spread[hit]
        * 10 ** (gain_db[hit] / 10)
    )
    ray_weight = pattern[:, None] * dphi / e_ref
    e = e.reshape(n_k, n_b) * ray_weight
    phis = np.broadcast_to(phi[:, None], (n_k, n_b))
    layers = []
    if lines:
        # A ray sees the nearest line in its band if nothing else hides the line itself:
        # the sight line to its axis point is clear. Testing the ray would be wrong: the
        # footprint-wide band reaches past the line, and for a chain lying on a seabed at
        # grazing incidence the ray half a sub-ray below it meets the seabed in front.
        seen = thin["id"] >= 0
        cand = np.flatnonzero(seen)
        if cand.size:
            q = thin["q"][cand]
            dist = np.linalg.norm(q, axis=1)
            sight = (q / dist[:, None]) @ T[:3, :3].T
            t_sight, _, _ = scene.intersect(o_m[cand], sight, skip=[ln.index for ln in lines])
            seen[cand[t_sight < dist - thin["radius"][cand]]] = False
        # The surface the ray meets behind the line keeps the part of its footprint the
        # line leaves open; a surface the ray meets in front of it stays whole.
        shadowed = (seen & (thin["t"] < t)).reshape(n_k, n_b)
        t_thin = np.where(seen, thin["t"], np.nan).reshape(n_k, n_b)
        id_thin = np.where(seen, thin["id"], -1).reshape(n_k, n_b)
        e_thin = np.zeros(t.shape)
        sid = thin["id"][seen]
        e_thin[seen] = (
            refl[sid]
            * thin["f"][seen]
            * thin["s"][seen] ** model.incidence_exponent
            * _incidence_mean(model.incidence_exponent)
            * range_gain(thin["t"][seen])
        )
        e_thin = e_thin.reshape(n_k, n_b) * ray_weight
        hit_thin = seen.reshape(n_k, n_b)
        e[shadowed] *= 1.0 - thin["f"].reshape(n_k, n_b)[shadowed]
        phi_thin = thin["phi"].reshape(n_k, n_b)
        layers.append((t_thin, id_thin, hit_thin, e_thin, phi_thin))
    t = np.where(hit, t, np.nan).reshape(n_k, n_b)
    ids = np.where(hit, ids, -1).reshape(n_k, n_b)
    hit = hit.reshape(n_k, n_b)
    # Pieces: strips then isolated halves, in continuous bin units u (bin i is [i, i+1)),
    # first the surfaces, then the thin lines.
    layers.insert(0, (t, ids, hit, e, phis))
    parts = [_pieces(*layer, dphi, res, model.jump_factor) for layer in layers]
    u_lo, u_hi, ph_lo, ph_hi, energy, beam, sid = (
        np.concatenate(c) if len(parts) > 1 else c[0] for c in zip(*parts, strict=True)
    )
    r0 = sonar.ranges[0] - res / 2
    u_lo = (u_lo - r0) / res
    u_hi = (u_hi - r0) / res
    keep = (u_hi >= 0) & (u_lo < n_r) & (energy > 0)
    u_lo, u_hi, ph_lo, ph_hi = u_lo[keep], u_hi[keep], ph_lo[keep], ph_hi[keep]
    energy, beam, sid = energy[keep], beam[keep], sid[keep]
    b0 = np.floor(u_lo).astype(np.int64)
    b1 = np.floor(u_hi).astype(np.int64)
    counts = b1 - b0 + 1
    rep = np.repeat(np.arange(len(b0)), counts)
    starts = np.cumsum(counts) - counts
    b = b0[rep] + (np.arange(rep.size) - starts[rep])
    width = (u_hi - u_lo)[rep]
    lo, hi = u_lo[rep], u_hi[rep]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(width > 1e-12, (np.minimum(hi, b + 1.0) - np.maximum(lo, b)) / width, 1.0)
        s = np.where(width > 1e-12, np.clip((b + 0.5 - lo) / width, 0.0, 1.0), 0.5)
    inside = (b >= 0) & (b < n_r)
    b, rep, frac, s = b[inside], rep[inside], frac[inside], s[inside]
    ec = energy[rep] * frac
    cell = b * n_b + beam[rep]
    img = np.bincount(cell, weights=ec, minlength=n_r * n_b).reshape(n_r, n_b)
    if not truth:
        return img, None
    # Truth: the strongest contribution per cell.
    best = np.zeros(n_r * n_b)
    np.maximum.at(best, cell, ec)
    win = (ec >= best[cell]) & (ec > 0)
    elev = np.full(n_r * n_b, np.nan, dtype=np.float32)
    sids = np.full(n_r * n_b, -1, dtype=np.int16)
    ph = ph_lo[rep] + s * (ph_hi[rep] - ph_lo[rep])
    elev[cell[win]] = ph[win]
    sids[cell[win]] = sid[rep][win]
    return img, PixelTruth(elev.reshape(n_r, n_b), sids.reshape(n_r, n_b))


def _amplitude_kernel(sigma_intensity: float) -> np.ndarray:
    """Gaussian amplitude point-spread kernel whose intensity |h|^2 has standard deviation
    ``sigma_intensity`` (cells), normalised so sum(h^2) = 1 (mean energy preserved)."""
    if sigma_intensity <= 1e-3:
        return np.ones(1, dtype=np.float32)
    sa = sigma_intensity * np.sqrt(2.0)
    half = max(1, int(np.ceil(2.5 * sa)))
    x = np.arange(-half, half + 1, dtype=np.float64)
    h = np.exp(-(x**2) / (4.0 * sigma_intensity**2))
    return (h / np.sqrt((h * h).sum())).astype(np.float32)


def _ghost(img: np.ndarray, res: float, model: ImageModel, rng: np.random.Generator) -> None:
    """Add, in place, a delayed fainter copy of a sector of beams (a second return)."""
    n_r, n_b = img.shape
    shift = int(round(rng.uniform(*model.ghost_extra_path_m) / res))
    gain = rng.uniform(*model.ghost_gain)
    width = max(2, int(rng.uniform(*model.ghost_sector) * n_b))
    start = int(rng.integers(0, max(1, n_b - width)))
    if 0 < shift < n_r:
        img[shift:, start : start + width] += gain * img[:-shift, start : start + width]


def detected_power(
    energy: np.ndarray, sonar: SonarConfig, model: ImageModel, rng: np.random.Generator
) -> np.ndarray:
    """Step 5: the square-law detected power (float32) of a noise-free energy image
    (n_ranges, n_beams): coherent speckle and point-spread blur, receiver noise, sidelobes.
    Its mean is ``energy`` blurred by the PSF plus ``noise_floor``."""
    img = np.asarray(energy, dtype=np.float32)
    res = sonar.range_resolution_m
    w_r = _amplitude_kernel(model.range_blur_m / res)
    dtheta = float(sonar.bearings[1] - sonar.bearings[0])
    bw = model.beamwidth_rad * model.reference_frequency_hz / sonar.frequency_hz
    w_b = _amplitude_kernel(bw / 2.3548 / dtheta)
    # Receiver noise enters with the echoes and passes the same beamformer and matched
    # filter; the kernels keep its mean power.
    amp = np.sqrt(
        img * np.float32(0.5 * (1.0 - model.sidelobe_level)) + np.float32(model.noise_floor / 2)
    )
    amp *= np.float32(np.sqrt(2.0))
    power = np.zeros_like(img)
    for _ in range(model.speckle_looks):
        # Complex Gaussian scatterer amplitudes per cell (Rayleigh modulus, uniform phase),
        # spread by the amplitude point-spread function.
        mod = rng.standard_exponential(img.shape, dtype=np.float32)
        np.sqrt(mod, out=mod)
        mod *= amp
        ph = rng.random(img.shape, dtype=np.float32)
        ph *= np.float32(2 * np.pi)
        f = np.empty((2, *img.shape), dtype=np.float32)
        np.cos(ph, out=f[0])
        np.sin(ph, out=f[1])
        f *= mod
        f = ndimage.correlate1d(f, w_r, axis=1, mode="constant")
        f = ndimage.correlate1d(f, w_b, axis=2, mode="constant")
        power += f[0] * f[0] + f[1] * f[1]
    power /= np.float32(model.speckle_looks)
    if model.sidelobe_level > 0:
        n = max(1, int(round(model.sidelobe_width_rad / dtheta * np.sqrt(3.0))))
        wide = ndimage.uniform_filter1d(img, n, axis=1, mode="constant")
        wide = ndimage.uniform_filter1d(wide, n, axis=1, mode="constant")
        power += np.float32(model.sidelobe_level) * wide
    return power


def quantise(power: np.ndarray, model: ImageModel) -> np.ndarray:
    """Step 6: log-compress power to dB, add the display gain, map ``[db_min, db_max]``
    onto [0, 1], apply the display gamma and quantise to uint8."""
    db = 10.0 * np.log10(np.maximum(power, np.float32(1e-30)))
    db += np.float32(model.display_gain_db)
    q = (db - np.float32(model.db_min)) * np.float32(1.0 / (model.db_max - model.db_min))
    np.clip(q, 0, 1, out=q)
    if model.display_gamma != 1.0:
        q **= np.float32(model.display_gamma)
    return (q * np.float32(255.0)).astype(np.uint8)


def render_power(
    scene,
    T_map_sonar: np.ndarray,
    sonar: SonarConfig,
    rng: np.random.Generator,
    model: ImageModel = ImageModel(),
    truth: bool = True,
) -> tuple[np.ndarray, PixelTruth | None]:
    """Steps 1-5 of one ping: the detected power (n_ranges, n_beams) float32 before the
    display, and its :class:`PixelTruth` (None if ``truth`` is False). Quantising it with
    :func:`quantise` under several display settings gives the same ping at each of them
    (same speckle, same noise), which is what a display-gain sweep should compare."""
    if not isinstance(rng, np.random.Generator):
        raise SimError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
    img, pixel_truth = clean_energy(scene, T_map_sonar, sonar, model, truth)
    res = sonar.range_resolution_m
    if model.ghost_probability > 0 and rng.random() < model.ghost_probability:
        _ghost(img, res, model, rng)
    return detected_power(img, sonar, model, rng), pixel_truth


def render(
    scene,
    T_map_sonar: np.ndarray,
    sonar: SonarConfig,
    rng: np.random.Generator,
    stamp: float = 0.0,
    model: ImageModel = ImageModel(),
    truth: bool = True,
) -> tuple[PolarImage, PixelTruth | None]:
    """Simulate one ping of ``sonar`` at ``T_map_sonar`` (4x4, map <- sonar) in ``scene``.

    Returns a uint8 :class:`~mapper.sonar.PolarImage` on the sonar's grid (bearings
    increasing, REP 103) and its :class:`PixelTruth` (None if ``truth`` is False; the image
    is the same either way). Deterministic given ``rng``.
    """
    power, pixel_truth = render_power(scene, T_map_sonar, sonar, rng, model, truth)
    image = PolarImage(
        quantise(power, model),
        sonar.ranges,
        sonar.bearings,
        stamp=float(stamp),
        vertical_aperture=sonar.vertical_aperture_rad,
    )
    return image, pixel_truth
