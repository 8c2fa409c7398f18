"""Proposal-mask routes: read an episode's masks, save edited ones into its log and into the live run's replay.

Saving replaces the episode's whole set (frames left out lose their masks), writes it into the MCAP
log (update_proposals) and, when the run is live, into replay (ReplayBuffers.set_proposals), which is
what the learner's grounding update samples from the next iteration on.

Saves of one episode run one at a time (the log rewrite and the replay update together). GET
answers the masks' `revision`; a PUT that sends it back is refused with 409 if someone saved the
episode since (a PUT without one overwrites, as before).
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request

from console.server import episodes as eps
from console.server.auth import require_token
from console.server.errors import GUARDED, WITH_BODY, responses
from console.server.routes_episodes import loaded
from console.server.routes_runs import manager
from console.server.schemas import EpisodeKind, ProposalsBody, RunName
from graft_core.episode_log import StaleProposals, proposals_lock, proposals_revision, update_proposals
from graft_core.replay.windows import frame_key
from graft_core.types import ProposalMasks

router = APIRouter(
    prefix="/api/runs/{run}/{kind}/{name}",
    tags=["masks"],
    dependencies=[Depends(require_token)],
    responses={**GUARDED, **responses(404)},
)


@router.get("/proposals", summary="the episode's proposal masks: frame -> (V, K, P) coverage and (V, K) validity")
def get_proposals(run: RunName, kind: EpisodeKind, name: str, request: Request) -> dict:
    _, ep = loaded(request, run, kind, name)
    shape = eps.mask_shape(manager(request).run_dir(run), list(ep.meta["views"]))
    return {
        "views": list(shape.views),
        "max_proposals": shape.proposals,
        "patches": shape.patches,
        "grid": shape.grid,
        "revision": proposals_revision(ep.meta),
        "frames": {
            str(t): {"masks": m.masks.round(4).tolist(), "valid": m.valid.tolist()}
            for t, m in sorted(ep.record.proposals.items())
        },
    }


def _array(rows: list, dtype, t: int, what: str, axes: str) -> np.ndarray:
    if not rows:
        return np.zeros((0,), dtype)
    try:
        return np.asarray(rows, dtype=dtype)
    except ValueError as err:  # ragged nesting: rows of different lengths
        raise HTTPException(
            422, f"frame {t}: {what} is ragged (its rows differ in length); expected a full {axes} array"
        ) from err


def _check(frames: dict, shape: eps.MaskShape, length: int) -> dict[int, ProposalMasks]:
    """Every frame's masks as ProposalMasks, or a 422 naming the first thing that is wrong."""
    want = (len(shape.views), shape.proposals, shape.patches)
    out = {}
    for t, fm in frames.items():
        if not 0 <= t <= length:
            raise HTTPException(422, f"frame {t} is outside 0..{length}")
        masks = _array(fm.masks, np.float32, t, "masks", "(V, K, P)")
        valid = _array(fm.valid, bool, t, "valid", "(V, K)")
        if masks.shape != want:
            raise HTTPException(
                422, f"frame {t}: masks have shape {list(masks.shape)}, expected (V, K, P) = {list(want)}"
            )
        if valid.shape != want[:2]:
            raise HTTPException(
                422, f"frame {t}: valid has shape {list(valid.shape)}, expected (V, K) = {list(want[:2])}"
            )
        if not np.all(np.isfinite(masks)) or masks.min() < 0 or masks.max() > 1:
            raise HTTPException(422, f"frame {t}: mask values are patch coverage in [0, 1]")
        out[t] = ProposalMasks(masks=masks, valid=valid)
    return out


@router.put(
    "/proposals",
    summary="save the episode's masks: into its log, and into the live run's replay",
    responses={**WITH_BODY, **responses(409)},
)
def put_proposals(run: RunName, kind: EpisodeKind, name: str, body: ProposalsBody, request: Request) -> dict:
    path = eps.episode_path(manager(request).run_dir(run), kind, name)
    with proposals_lock(path):
        _, ep = loaded(request, run, kind, name)  # the log as the previous save left it
        shape = eps.mask_shape(manager(request).run_dir(run), list(ep.meta["views"]))
        proposals = _check(body.frames, shape, int(ep.meta["length"]))
        try:
            revision = update_proposals(path, proposals, expected_revision=body.revision)
        except StaleProposals as err:
            raise HTTPException(409, str(err)) from err
        finally:
            request.app.state.episode_cache.forget(path)
        live = manager(request).live_learner(run)
        sent = 0
        if live is not None:
            episode_id = ep.record.episode_id
            blank = ProposalMasks(
                np.zeros((len(shape.views), shape.proposals, shape.patches), np.float32),
                np.zeros((len(shape.views), shape.proposals), bool),
            )
            # Frames that lost their masks stop supervising too. The learner applies them to the frames its
            # replay holds (every frame of a finished episode, and of the demonstrations).
            frames = set(ep.record.proposals) | set(proposals)
            updates = {frame_key(episode_id, t): proposals.get(t, blank) for t in frames}
            live.set_proposals(updates)
            sent = len(updates)
    return {
        "revision": revision,
        "saved_frames": sorted(proposals),
        "replay_frames_updated": sent,
        "live": live is not None,
    }
