"""The compiled DBSCAN gives scikit-learn's labels exactly (cores, numbering, border ties)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from sklearn.cluster import DBSCAN

from mapper.fusion.clustering import cluster_features, cluster_two_images


def _sklearn(xy, eps, min_samples):
    return DBSCAN(eps=eps, min_samples=min_samples, algorithm="ball_tree").fit_predict(xy)


# Coordinates on a coarse lattice put many pairs at exactly eps and many border points
# between two clusters: the ties scikit-learn resolves by its visiting order.
_lattice = arrays(np.float64, st.tuples(st.integers(1, 60), st.just(2)),
                  elements=st.integers(-8, 8).map(lambda v: v * 0.025))  # fmt: skip
_free = arrays(np.float64, st.tuples(st.integers(1, 60), st.just(2)),
               elements=st.floats(-0.3, 0.3, allow_nan=False))  # fmt: skip


@settings(max_examples=150, deadline=None)
@given(
    xy=st.one_of(_lattice, _free),
    eps=st.sampled_from([0.025, 0.05, 0.0354, 0.1]),
    min_samples=st.integers(1, 7),
)
def test_labels_equal_scikit_learn(xy, eps, min_samples):
    assert (cluster_features(xy, eps, min_samples) == _sklearn(xy, eps, min_samples)).all()


def test_labels_equal_scikit_learn_on_a_real_frame(monkeypatch):
    import mapper.fusion.fuse as fuse
    from mapper.fusion import FusionConfig, OrthogonalFusion
    from mapper.sim.dive import simulate_dive

    seen = []

    def spy(xy_h, xy_v, eps, min_samples):
        seen.append((xy_h, xy_v, eps, min_samples))
        return cluster_two_images(xy_h, xy_v, eps, min_samples)

    monkeypatch.setattr(fuse, "cluster_two_images", spy)
    dive = simulate_dive("piling", seed=0, duration_s=2.0)
    OrthogonalFusion(dive.rig, FusionConfig(), 0).process(dive.frame(5).pair)
    ((xy_h, xy_v, eps, min_samples),) = seen
    for xy in (xy_h, xy_v):
        assert xy.shape[0] > 200
        labels = cluster_features(xy, eps, min_samples)
        assert labels.max() >= 1
        assert (labels == _sklearn(xy, eps, min_samples)).all()


def test_two_images_are_numbered_apart_as_one_call_would():
    rng = np.random.default_rng(3)
    a = np.vstack([rng.normal([2, 0], 0.03, (80, 2)), rng.uniform(0, 4, (40, 2))])
    b = np.vstack([rng.normal([2, 0.1], 0.03, (60, 2)), rng.normal([3, 0], 0.02, (50, 2))])
    la, lb = cluster_two_images(a, b, 0.05, 5)
    joint = _sklearn(np.vstack([a, b + [200.0, 0.0]]), 0.05, 5)
    assert (np.concatenate([la, lb]) == joint).all()
    empty = np.zeros((0, 2))
    la, lb = cluster_two_images(a, empty, 0.05, 5)
    assert (la == _sklearn(a, 0.05, 5)).all() and lb.shape == (0,)


@pytest.mark.parametrize(
    "xy, eps, field",
    [
        (np.zeros((3, 3)), 0.05, "xy"),
        (np.array([[0.0, np.nan]]), 0.05, "xy"),
        (np.zeros((3, 2)), 0.0, "eps"),
        (np.zeros((3, 2)), float("inf"), "eps"),
    ],
)
def test_bad_input_names_the_field(xy, eps, field):
    with pytest.raises(ValueError, match=field):
        cluster_features(xy, eps, 5)
