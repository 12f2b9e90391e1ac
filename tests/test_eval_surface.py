"""Surface metrics: MAE/RMSE from an SDF, completeness against reference points."""

import numpy as np
import pytest

from mapper.eval.surface import EvalError, mesh_sdf, surface_errors, surface_metrics


def _sphere_sdf(p):
    return np.linalg.norm(p, axis=1) - 1.0


def test_errors_and_metrics_on_a_sphere():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    off = rng.choice([-0.02, 0.02], size=2000)
    pts = d * (1.0 + off)[:, None]
    np.testing.assert_allclose(surface_errors(pts, _sphere_sdf), 0.02, atol=1e-12)
    ref = d[:1000]  # reconstructed near the first half of the reference only
    m = surface_metrics(pts[:1000], _sphere_sdf, ref, radius=0.05)
    assert m["mae_cm"] == pytest.approx(2.0) and m["rmse_cm"] == pytest.approx(2.0)
    assert m["completeness"] == pytest.approx(1.0) and m["n_points"] == 1000
    up = pts[d[:, 2] > 0.1]  # reconstruct the upper cap only
    far = d[d[:, 2] < -0.1]  # reference points more than 0.2 m below any of it
    m2 = surface_metrics(up, _sphere_sdf, np.vstack([d[d[:, 2] > 0.1], far]), radius=0.05)
    n_up = int((d[:, 2] > 0.1).sum())
    assert m2["completeness"] == pytest.approx(n_up / (n_up + len(far)))


def test_empty_and_bad_input():
    m = surface_metrics(np.zeros((0, 3)), _sphere_sdf, np.ones((3, 3)))
    assert np.isnan(m["mae_cm"]) and m["completeness"] == 0.0 and m["n_points"] == 0
    with pytest.raises(EvalError, match="points_map"):
        surface_errors(np.zeros((3, 2)), _sphere_sdf)
    with pytest.raises(EvalError, match="NaN"):
        surface_errors(np.full((1, 3), np.nan), _sphere_sdf)
    with pytest.raises(EvalError, match="radius"):
        surface_metrics(np.zeros((1, 3)), _sphere_sdf, radius=0)


def test_mesh_sdf_matches_an_analytic_plane():
    v = np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], float)
    t = np.array([[0, 1, 2], [0, 2, 3]])
    f = mesh_sdf(v, t)
    p = np.array([[0.0, 0.0, 0.3], [1.0, 2.0, -0.1]])
    np.testing.assert_allclose(surface_errors(p, f), [0.3, 0.1], atol=1e-5)
