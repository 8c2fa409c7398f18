"""Can a representation of the frozen prefix say where the task's objects are? A held-out linear probe.

Success on the lab tasks turns on millimetres, so whatever judges a chunk (the critics) must be able to
tell where the object is. Given features (N, F) of episode-start frames and the objects' planar offsets
(N, 2K) that the task drew, dual-form ridge regression is fitted on the first `n_train` rows (features
standardised on them) and scored on the rest: R^2 and RMS error per offset component.
"""

from __future__ import annotations

import numpy as np


def ridge_probe(features: np.ndarray, targets: np.ndarray, n_train: int, lam: float) -> dict[str, list[float]]:
    """features (N, F), targets (N, T) -> held-out {"r2": [T], "rmse": [T]} of a ridge fit on rows [:n_train].

    The dual form solves an (n_train, n_train) system, so F may be far larger than N (every token of
    every view); lam is scaled by F so one value suits features of any width.
    """
    n = len(features)
    if not 1 < n_train < n:
        raise ValueError(f"n_train must leave rows to fit and to score: 1 < n_train < {n}, got {n_train}")
    if targets.shape[0] != n:
        raise ValueError(f"{n} feature rows but {targets.shape[0]} target rows")
    x = features.astype(np.float64)
    x = (x - x[:n_train].mean(0)) / (x[:n_train].std(0) + 1e-6)
    train, test = x[:n_train], x[n_train:]
    mean = targets[:n_train].mean(0)
    gram = train @ train.T  # (n_train, n_train)
    dual = np.linalg.solve(gram + lam * x.shape[1] * np.eye(n_train), targets[:n_train] - mean)
    error = test @ (train.T @ dual) + mean - targets[n_train:]  # (N - n_train, T)
    spread = ((targets[n_train:] - mean) ** 2).sum(0)
    return {"r2": (1 - (error**2).sum(0) / spread).tolist(), "rmse": np.sqrt((error**2).mean(0)).tolist()}
