"""Byte encodings used inside the log: camera frames, proposal masks and JSON-safe values."""

from __future__ import annotations

import base64
import io
import json
from typing import Any

import numpy as np
from PIL import Image

from graft_core.episode_log.format import EpisodeLogConfig
from graft_core.types import ProposalMasks


def encode_image(image: np.ndarray, config: EpisodeLogConfig) -> bytes:
    """uint8 (H, W, 3) -> compressed bytes in `config.image_format`."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"camera images must be uint8 (H, W, 3), got {image.dtype} {image.shape}")
    buf = io.BytesIO()
    pil = Image.fromarray(np.ascontiguousarray(image))
    if config.image_format == "png":
        pil.save(buf, format="PNG", compress_level=config.png_compress_level)
    else:
        pil.save(buf, format=config.image_format.upper(), quality=config.jpeg_quality)
    return buf.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    """Compressed bytes -> uint8 (H, W, 3); bit-exact for png."""
    with Image.open(io.BytesIO(data)) as pil:
        if pil.mode != "RGB":
            pil = pil.convert("RGB")
        return np.array(pil, dtype=np.uint8)


def encode_proposals(t: int, proposals: ProposalMasks, views: list[str]) -> dict:
    """ProposalMasks of frame t -> the /proposals JSON record (masks as base64 float32)."""
    masks = np.asarray(proposals.masks, dtype="<f4")  # (V, K, P)
    valid = np.asarray(proposals.valid, dtype=bool)  # (V, K)
    if masks.ndim != 3 or valid.shape != masks.shape[:2]:
        raise ValueError(f"proposal masks must be (V, K, P) with valid (V, K), got {masks.shape} {valid.shape}")
    if views and masks.shape[0] != len(views):
        raise ValueError(f"proposal masks have {masks.shape[0]} views, the log has {len(views)}: {views}")
    return {
        "t": int(t),
        "views": list(views),
        "shape": list(masks.shape),
        "masks": base64.b64encode(np.ascontiguousarray(masks).tobytes()).decode("ascii"),
        "valid": valid.tolist(),
    }


def decode_proposals(record: dict) -> tuple[int, ProposalMasks]:
    """The /proposals JSON record -> (t, ProposalMasks), bit-exact."""
    shape = tuple(int(n) for n in record["shape"])
    masks = np.frombuffer(base64.b64decode(record["masks"]), dtype="<f4").reshape(shape)
    valid = np.asarray(record["valid"], dtype=bool).reshape(shape[:2])
    return int(record["t"]), ProposalMasks(masks=masks.astype(np.float32), valid=valid)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (set, frozenset)):
        return sorted(value, key=str)
    return str(value)


def dumps(value: Any) -> bytes:
    """JSON bytes; numpy values become lists/numbers, sets sorted lists, anything else its str()."""
    return json.dumps(value, default=_jsonable, separators=(",", ":")).encode("utf-8")


def to_json_value(value: Any) -> Any:
    """What `value` reads back as after a trip through the log's JSON."""
    return json.loads(dumps(value))
