"""A small stand-alone sonar image renderer for the fusion tests (not the simulator).

Analytic first-hit ray casting with elevation sub-rays per beam, Lambertian backscatter
summed per (range, beam) cell, Gamma speckle, a Rayleigh floor and log compression to uint8.
It also returns the per-pixel true elevation (energy-weighted), NaN where nothing was hit.
"""

from __future__ import annotations

import numpy as np

from mapper.rig import Rig
from mapper.sonar import PolarImage, SonarPair, spherical_to_cartesian


def render(
    scene,
    T_map_sonar: np.ndarray,
    ranges: np.ndarray,
    bearings: np.ndarray,
    aperture: float,
    rng: np.random.Generator,
    n_sub: int = 48,
    looks: float = 7.0,
    floor: float = 0.02,
    dyn_db: float = 40.0,
    noise: bool = True,
) -> tuple[PolarImage, np.ndarray]:
    n_r, n_b = ranges.size, bearings.size
    phi = np.linspace(-aperture / 2, aperture / 2, n_sub)
    bb, pp = np.meshgrid(bearings, phi, indexing="ij")
    d_s = spherical_to_cartesian(np.ones(bb.size), bb.ravel(), pp.ravel())
    R, o = T_map_sonar[:3, :3], T_map_sonar[:3, 3]
    d = d_s @ R.T
    t, nrm, ids = scene.intersect(np.broadcast_to(o, d.shape).copy(), d)
    res = ranges[1] - ranges[0]
    ri = np.round(t / res).astype(np.int64) - 1 if np.isfinite(t).any() else None
    ok = np.isfinite(t) & (ri >= 0) & (ri < n_r)
    cos_inc = np.clip(-(d * nrm).sum(1), 0.0, 1.0)
    refl = np.asarray(scene.reflectivity)[np.where(ids >= 0, ids, 0)]
    e = refl * cos_inc
    beam = np.repeat(np.arange(n_b), n_sub)
    flat = ri[ok] * n_b + beam[ok]
    lin = np.bincount(flat, e[ok], n_r * n_b).reshape(n_r, n_b)
    wphi = np.bincount(flat, e[ok] * pp.ravel()[ok], n_r * n_b).reshape(n_r, n_b)
    cnt = np.bincount(flat, minlength=n_r * n_b).reshape(n_r, n_b)
    with np.errstate(invalid="ignore", divide="ignore"):
        elev = np.where(cnt > 0, wphi / np.where(lin > 0, lin, 1), np.nan)
    lin = lin / (n_sub / 8)
    if noise:
        lin = lin * rng.gamma(looks, 1.0 / looks, lin.shape)
        lin = lin + floor * rng.rayleigh(1.0, lin.shape)
    db = 10 * np.log10(np.maximum(lin, 1e-12))
    img = np.clip((db + dyn_db) / dyn_db * 255.0, 0, 255).astype(np.uint8)
    return PolarImage(img, ranges, bearings, 0.0, aperture), elev


def render_pair(scene, rig: Rig, T_map_body: np.ndarray, seed: int = 0, stamp: float = 0.0, **kw):
    rng = np.random.default_rng(seed)
    out = []
    for which, cfg in (("horizontal", rig.horizontal), ("vertical", rig.vertical)):
        T = T_map_body @ rig.sonar_mount(which)
        img, elev = render(scene, T, cfg.ranges, cfg.bearings, cfg.vertical_aperture_rad, rng, **kw)
        img = PolarImage(img.intensities, img.ranges, img.bearings, stamp, img.vertical_aperture)
        out.append((img, elev))
    return SonarPair(out[0][0], out[1][0]), out[0][1], out[1][1]
