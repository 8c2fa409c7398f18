"""How much of the demonstrated chunks the proprioceptive state alone predicts: a floor for the prior.

A small MLP maps the standardised state (8,) to the whole chunk (H * A,) on the windows of a random
85 % of the demonstrations and is scored on the windows of the other 15 % (whole episodes held out,
so neighbouring windows do not leak). Where a pretrained prior's open-loop error
(`graft open-loop`) is above this probe's, the prior has not learnt what the state already tells it
(the gripper's opening and height decide each task's phase), before any question of vision.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from graft_core.model.state_norm import StateNormalizer
from graft_core.replay.windows import episode_windows
from graft_core.types import EpisodeRecord


@dataclass
class StateProbeResult:
    train_windows: int
    held_out_windows: int
    rms_error: np.ndarray  # (A,) held-out RMS error per action dimension over the chunk


def state_probe(
    records: Sequence[EpisodeRecord], horizon: int = 10, steps: int = 3000, seed: int = 0
) -> StateProbeResult:
    if len(records) < 4:
        raise ValueError(f"{len(records)} demonstrations: too few to hold some out")
    generator = torch.Generator().manual_seed(seed)
    held_out = set(torch.randperm(len(records), generator=generator)[: max(1, round(0.15 * len(records)))].tolist())
    states, chunks, is_test = [], [], []
    for index, record in enumerate(records):
        for window in episode_windows(record, horizon):
            states.append(record.observations[window.obs_key[1]]["state"])
            chunks.append(window.actions)
            is_test.append(index in held_out)
    x = torch.from_numpy(np.asarray(states, dtype=np.float32))  # (W, 8)
    y = torch.from_numpy(np.asarray(chunks, dtype=np.float32))  # (W, H, A)
    test_mask = torch.tensor(is_test)
    train, test = torch.nonzero(~test_mask).squeeze(1), torch.nonzero(test_mask).squeeze(1)
    normalize = StateNormalizer(x.shape[1])
    normalize.fit(x[train])  # the prior's own standardisation, on the training windows only
    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Linear(x.shape[1], 256), nn.SiLU(), nn.Linear(256, 256), nn.SiLU(), nn.Linear(256, y[0].numel())
    )
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        batch = train[torch.randint(0, len(train), (64,), generator=generator)]
        loss = (net(normalize(x[batch])) - y[batch].flatten(1)).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        error = net(normalize(x[test])).view_as(y[test]) - y[test]  # (W_test, H, A)
    return StateProbeResult(len(train), len(test), error.pow(2).mean((0, 1)).sqrt().numpy())
