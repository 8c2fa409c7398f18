"""The held-out ridge probe behind `graft bench locate`."""

from __future__ import annotations

import numpy as np
import pytest

from console.bench.locate_probe import ridge_probe


def test_a_linear_code_is_recovered_and_noise_is_not():
    rng = np.random.default_rng(0)
    targets = rng.uniform(-30, 30, (200, 2))  # mm
    mixing = rng.normal(size=(2, 500))
    features = targets @ mixing + 0.01 * rng.normal(size=(200, 500))  # F > N: the dual form's case
    fit = ridge_probe(features, targets, n_train=150, lam=1e-4)
    assert min(fit["r2"]) > 0.99 and max(fit["rmse"]) < 1.0
    noise = ridge_probe(rng.normal(size=(200, 500)), targets, n_train=150, lam=1e-2)
    assert max(noise["r2"]) < 0.1


def test_bad_splits_are_refused():
    with pytest.raises(ValueError, match="n_train"):
        ridge_probe(np.zeros((10, 3)), np.zeros((10, 2)), n_train=10, lam=1.0)
    with pytest.raises(ValueError, match="target rows"):
        ridge_probe(np.zeros((10, 3)), np.zeros((9, 2)), n_train=5, lam=1.0)
