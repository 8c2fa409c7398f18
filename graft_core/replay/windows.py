"""Cut a finished episode into the H-step replay windows of the chunk-level MDP.

A window omega_j = (s_j, a^exec_{j:j+H-1}, R_j, s_{j+H}, m_j) starts at every executed step
j = 0 .. T-1 of an episode with T steps and T + 1 observations s_0 .. s_T.

- Return: R_j is the undiscounted sum r_j + ... + r_{j+H-1} over the steps the window spans.
  Rewards are sparse (1 at success). The discount gamma is applied once per window, in the critic
  target y = R + gamma * m * min Q(s', a') (eq. critic_target): the window is one step of the
  chunk-level MDP, so nothing is discounted inside it.
- Episode end, terminated (a terminal state: success or an unrecoverable failure): windows with
  j + H > T are kept. Their actions are padded by repeating the last executed action a_{T-1}, s'
  is the terminal observation s_T, and R_j sums the rewards up to T. Every window whose span
  reaches the terminal step (j + H >= T) has m = 0: there is nothing to bootstrap from.
- Episode end, truncated (time limit) or merely stopped: the last observation is an ordinary state,
  so the window with j + H == T keeps m = 1, and windows with j + H > T are dropped (there is no
  s_{j+H} to bootstrap from, and padding would invent actions that were never executed). An
  episode shorter than H yields no windows. `terminated` takes precedence when both flags are set.
- Optionally a cut-off episode ends its attempt (`truncation_ends_attempt=True`, as HIL-SERL's robot
  envs end an episode at its time limit): a truncated episode is then cut like a terminated one, its
  last state worth nothing, so a policy that stalls until the time limit learns that the stall is
  worthless instead of bootstrapping from a critic's guess at the stalled state.
- Human corrections (the paper: "replay windows may cross replanning blocks and include human
  corrections"): a window that spans steps with h_t = 1 is kept with the actions actually executed
  (the person's where h_t = 1, the policy's elsewhere) and has `has_intervention` set; the replay
  buffers also put it in the demonstration buffer.
- Optionally a takeover ends the policy's attempt (`takeover_ends_attempt=True`): a person steps in
  because autonomous recovery is unlikely, so for the policy's own windows the takeover step k is a
  terminal state worth nothing. A window that starts on a policy step and reaches k (j + H >= k) is
  cut there like a terminated episode: its actions are a_j .. a_{k-1} padded with a_{k-1}, s' = s_k,
  R_j sums the rewards before k, m = 0, and it holds no correction; these windows are kept even where
  the episode-end rules above would drop a window starting at j. Without the cut, a stall that the
  person then finishes earns the person's success through the bootstrap.
- Frames are named (episode_id, t); `proposal_key` is (episode_id, j) where the episode carries
  valid proposal masks for step j, else None.
- Monte-Carlo return-to-go (`mc_return`, not in the paper: the `stable` recipe's critic targets and its
  ranking gate use it): G_j = R_j + gamma * m_j * G_{j'} with j' the window's end step (the start of the
  window that follows it in the chunk-level MDP) and G = 0 past the attempt's end, so gamma applies once
  per window as in the critic target. A window whose continuation would be dropped (past a time limit)
  still gives its G as the sum of the rewards it reaches: a lower bound, the rewards being non-negative.
  With `takeover_ends_attempt` a takeover ends the sum, so G measures the policy's autonomous success.
"""

from __future__ import annotations

import numpy as np

from graft_core.config import ReplayConfig
from graft_core.types import EpisodeRecord, Window


def frame_key(episode_id: str, step: int) -> tuple[str, int]:
    """The replay key of observation s_step of an episode."""
    return (episode_id, int(step))


def _check_episode(episode: EpisodeRecord) -> None:
    t = episode.length
    if episode.actions.ndim != 2:
        raise ValueError(f"episode {episode.episode_id!r}: actions must be (T, A), got {episode.actions.shape}")
    if len(episode.observations) != t + 1:
        raise ValueError(
            f"episode {episode.episode_id!r}: {t} steps need {t + 1} observations, got {len(episode.observations)}"
        )
    for name in ("rewards", "interventions"):
        shape = np.shape(getattr(episode, name))
        if shape != (t,):
            raise ValueError(f"episode {episode.episode_id!r}: {name} must be ({t},), got {shape}")


def takeover_after(interventions: np.ndarray) -> np.ndarray:
    """(T,) bool h_t -> (T,) int: for each step j, the first takeover step k >= j (a step with h_k = 1
    whose predecessor has h = 0, or step 0 when h_0 = 1), or T when none follows."""
    t_len = len(interventions)
    starts = interventions & ~np.concatenate([[False], interventions[:-1]])  # (T,)
    nxt = np.full(t_len + 1, t_len, dtype=np.int64)
    for j in range(t_len - 1, -1, -1):
        nxt[j] = j if starts[j] else nxt[j + 1]
    return nxt[:t_len]


def episode_windows(
    episode: EpisodeRecord,
    horizon: int,
    takeover_ends_attempt: bool = False,
    gamma: float | None = None,
    truncation_ends_attempt: bool = False,
) -> list[Window]:
    """All valid windows of `episode`, in step order (see the module docstring for the end rules); `gamma`
    (default ReplayConfig's) discounts the windows' Monte-Carlo returns, once per window."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    _check_episode(episode)
    gamma = ReplayConfig().gamma if gamma is None else float(gamma)

    t_len = episode.length
    actions = np.asarray(episode.actions, dtype=np.float32)
    rewards = np.asarray(episode.rewards, dtype=np.float32)
    interventions = np.asarray(episode.interventions, dtype=bool)
    eid = episode.episode_id
    terminated = bool(episode.terminated) or (truncation_ends_attempt and bool(episode.truncated))
    # Cumulative sums give every R_j and "any h_t in the span" without a per-window loop over steps.
    reward_cum = np.concatenate([[0.0], np.cumsum(rewards, dtype=np.float64)])
    interv_cum = np.concatenate([[0], np.cumsum(interventions, dtype=np.int64)])

    next_takeover = takeover_after(interventions) if takeover_ends_attempt else np.full(t_len, t_len)
    spans: list[tuple[int, bool, bool]] = []  # per start j: (end step, no bootstrap, kept)
    for j in range(t_len):
        takeover = int(next_takeover[j])
        if not interventions[j] and takeover < t_len and j + horizon >= takeover:
            spans.append((takeover, True, True))  # the policy's attempt ends where the person steps in
        elif terminated and j + horizon >= t_len:
            spans.append((t_len, True, True))
        elif j + horizon <= t_len:
            spans.append((j + horizon, False, True))
        else:
            spans.append((t_len, True, False))  # runs past a time limit: no s_{j+H} to bootstrap from
    mc = np.zeros(t_len + 1, dtype=np.float64)  # G_j; G_T = 0: nothing follows the last step
    for j in range(t_len - 1, -1, -1):
        end, stop, _ = spans[j]
        mc[j] = reward_cum[end] - reward_cum[j] + (0.0 if stop else gamma * mc[end])
    windows: list[Window] = []
    for j, (end, stop, kept) in enumerate(spans):
        if not kept:
            continue
        chunk = actions[j:end]
        if end - j < horizon:  # a terminal state inside the window: pad with the last action before it
            chunk = np.concatenate([chunk, np.repeat(actions[end - 1 : end], horizon - (end - j), axis=0)])
        proposal = episode.proposals.get(j)
        windows.append(
            Window(
                obs_key=frame_key(eid, j),
                next_obs_key=frame_key(eid, end),
                actions=np.ascontiguousarray(chunk),
                ret=float(reward_cum[end] - reward_cum[j]),
                bootstrap=0.0 if stop else 1.0,
                has_intervention=bool(interv_cum[end] - interv_cum[j] > 0),
                proposal_key=frame_key(eid, j) if proposal is not None and proposal.any_valid else None,
                mc_return=float(mc[j]),
            )
        )
    return windows
