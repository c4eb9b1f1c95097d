"""The segmentation scores of cnmprep.geometry.planes.metrics against scikit-learn's, on random label maps.

The project keeps its own contingency-table implementation (measured 1.5-1.7x faster than
``sklearn.metrics`` on 640x480 maps with identical values, see ``docs/architecture.md``); scikit-learn is
the independent reference here."""

from __future__ import annotations

import numpy as np
import pytest

sklearn_metrics = pytest.importorskip("sklearn.metrics", reason="scikit-learn (a dev dependency) is not installed")

from cnmprep.geometry.planes.metrics import rand_index, variation_of_information  # noqa: E402


def _entropy(labels: np.ndarray) -> float:
    p = np.unique(labels, return_counts=True)[1] / labels.size
    return float(-(p * np.log(p)).sum())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rand_index_and_voi_equal_scikit_learn(seed):
    rng = np.random.default_rng(seed)
    gt = (np.arange(60)[:, None] // 10 * 8 + np.arange(80)[None] // 10).astype(np.int32)
    pred = gt.copy()
    flip = rng.random(gt.shape) < 0.2
    pred[flip] = rng.integers(0, 70, int(flip.sum()))
    mask = rng.random(gt.shape) < 0.8
    g, p = gt[mask], pred[mask]
    assert rand_index(pred, gt, mask) == pytest.approx(sklearn_metrics.rand_score(g, p), abs=1e-12)
    voi = _entropy(g) + _entropy(p) - 2 * sklearn_metrics.mutual_info_score(g, p)
    assert variation_of_information(pred, gt, mask) == pytest.approx(voi, abs=1e-9)
    assert variation_of_information(gt, gt) == 0.0 and rand_index(gt, gt) == 1.0
