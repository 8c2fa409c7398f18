"""Checking a weight state against a module's before any weight is copied, so a refused state changes nothing."""

from __future__ import annotations

from torch import Tensor


def check_state_fits(own: dict[str, Tensor], state: dict[str, Tensor], what: str, finite: bool = False) -> None:
    """Raise ValueError, naming the first problem, unless `state` has exactly `own`'s names and shapes (and,
    with `finite`, only finite floating values). `what` names the weights in the message ("trainable weights")."""
    if set(state) != set(own):
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        raise ValueError(f"{what} do not match: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for name, value in state.items():
        if value.shape != own[name].shape:
            raise ValueError(f"{what}: {name} has shape {tuple(value.shape)}, expected {tuple(own[name].shape)}")
        if finite and value.is_floating_point() and not bool(value.isfinite().all()):
            raise ValueError(f"{what}: {name} holds non-finite values")
