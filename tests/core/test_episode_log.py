"""Episode logs: exact round trip, Foxglove schemas, crash safety, bad files, proposal edits."""

from __future__ import annotations

import gc
import json
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from graft_core.episode_log import (
    EpisodeLogConfig,
    EpisodeLogError,
    EpisodeLogWriter,
    StaleProposals,
    episode_log_path,
    list_episode_logs,
    list_unfinished,
    load_episodes,
    load_summaries,
    proposals_revision,
    read_episode,
    read_episode_summary,
    read_proposals,
    update_proposals,
    write_episode,
)
from graft_core.types import EpisodeRecord, ProposalMasks

VIEWS = ("side", "wrist")
K, P = 3, 16  # proposals per view, patches per view (32 px images, 8 px patches)


def make_observation(rng: np.random.Generator, t: int) -> dict:
    quat_wxyz = rng.normal(size=4)
    quat_wxyz /= np.linalg.norm(quat_wxyz)
    state = np.concatenate([rng.normal(size=3), quat_wxyz, rng.uniform(size=1)]).astype(np.float32)
    return {
        "images": {v: rng.integers(0, 256, size=(32, 32, 3), dtype=np.uint8) for v in VIEWS},
        "instruction": "pipette 10 uL into well A1" if t < 8 else "then cap the tube",
        "state": state,
    }


def make_proposals(rng: np.random.Generator) -> ProposalMasks:
    masks = rng.uniform(size=(len(VIEWS), K, P)).astype(np.float32)
    masks[:, :, ::2] = (masks[:, :, ::2] > 0.5).astype(np.float32)  # hard and soft values both
    valid = rng.uniform(size=(len(VIEWS), K)) > 0.3
    return ProposalMasks(masks=masks, valid=valid)


def make_record(seed: int = 0, length: int = 12, episode_id: str = "ep-0") -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    interventions = np.zeros(length, dtype=bool)
    interventions[4:7] = True
    return EpisodeRecord(
        episode_id=episode_id,
        observations=[make_observation(rng, t) for t in range(length + 1)],
        actions=rng.uniform(-1, 1, size=(length, 7)).astype(np.float32),
        rewards=rng.normal(size=length).astype(np.float32),
        interventions=interventions,
        terminated=True,
        truncated=False,
        is_demonstration=True,
        proposals={0: make_proposals(rng), length // 2: make_proposals(rng)},
        success=True,
        info={"failure_mode": None, "policy_version": 3, "notes": ["ok"]},
    )


META = {"task": "pipette_transfer", "method": "graft", "seed": 7}


def assert_proposals_equal(a: dict[int, ProposalMasks], b: dict[int, ProposalMasks]) -> None:
    assert sorted(a) == sorted(b)
    for t in a:
        assert a[t].masks.dtype == b[t].masks.dtype == np.float32
        np.testing.assert_array_equal(a[t].masks, b[t].masks)
        np.testing.assert_array_equal(a[t].valid, b[t].valid)


def assert_records_equal(a: EpisodeRecord, b: EpisodeRecord) -> None:
    assert a.episode_id == b.episode_id
    assert len(a.observations) == len(b.observations) == a.length + 1
    for oa, ob in zip(a.observations, b.observations, strict=True):
        assert list(oa["images"]) == list(ob["images"])
        for v in oa["images"]:
            assert ob["images"][v].dtype == np.uint8
            np.testing.assert_array_equal(oa["images"][v], ob["images"][v])
        assert oa["instruction"] == ob["instruction"]
        assert ob["state"].dtype == np.float32
        np.testing.assert_array_equal(oa["state"], ob["state"])
    for name in ("actions", "rewards", "interventions"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)
    assert (a.terminated, a.truncated, a.is_demonstration, a.success) == (
        b.terminated,
        b.truncated,
        b.is_demonstration,
        b.success,
    )
    assert a.info == b.info
    assert (a.expert_actions is None) == (b.expert_actions is None)
    if a.expert_actions is not None:
        np.testing.assert_array_equal(a.expert_actions, b.expert_actions)
    assert_proposals_equal(a.proposals, b.proposals)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    record = make_record()
    path = write_episode(tmp_path / "episode_000000.mcap", record, META)
    assert path.exists() and not list(tmp_path.glob("*.partial"))

    loaded = read_episode(path)
    assert_records_equal(record, loaded.record)
    assert loaded.meta["task"] == "pipette_transfer" and loaded.meta["seed"] == 7
    assert loaded.meta["views"] == list(VIEWS)
    assert loaded.meta["instruction"] == "pipette 10 uL into well A1"
    assert [s["t"] for s in loaded.steps] == list(range(12))
    assert loaded.steps[-1]["success"] is True

    summary = read_episode_summary(path)
    assert (summary.episode_id, summary.length, summary.interventions) == ("ep-0", 12, 3)
    assert (summary.success, summary.terminated, summary.truncated) == (True, True, False)
    assert summary.is_demonstration and summary.task == "pipette_transfer" and summary.method == "graft"
    assert summary.proposal_frames == [0, 6]


def test_expert_action_labels_round_trip(tmp_path: Path) -> None:
    record = make_record(seed=3, length=6)
    assert read_episode(write_episode(tmp_path / "plain.mcap", record, META)).record.expert_actions is None
    record.expert_actions = np.clip(record.actions + 0.25, -1.0, 1.0).astype(np.float32)  # (T, A)
    loaded = read_episode(write_episode(tmp_path / "labelled.mcap", record, META))
    assert_records_equal(record, loaded.record)  # executed actions and the labels both kept exactly
    assert not np.array_equal(loaded.record.actions, loaded.record.expert_actions)


def test_streaming_writer_matches_the_record(tmp_path: Path) -> None:
    record = make_record(seed=1, length=5)
    record.proposals = {2: record.proposals[0]}
    record.info = {"failure_mode": "dropped_tube"}
    record.success, record.terminated, record.truncated = False, False, True
    path = tmp_path / "episode_000001.mcap"
    writer = EpisodeLogWriter(path, {"episode_id": "ep-1", "is_demonstration": True, **META})
    for t in range(record.length):
        info = {"policy_version": 2, "success": False, "grasp": np.float32(0.5)}
        writer.write_step(
            t, record.observations[t], record.actions[t], record.rewards[t], record.interventions[t], info
        )
        if t == 2:
            writer.write_proposals(2, record.proposals[2])
    writer.write_final_observation(record.observations[-1])
    assert writer.partial_path.exists() and not path.exists()
    assert writer.close(terminated=False, truncated=True, success=False, failure_mode="dropped_tube") == path
    assert path.exists() and not writer.partial_path.exists()

    loaded = read_episode(path)
    record.episode_id = "ep-1"
    assert_records_equal(record, loaded.record)
    assert loaded.steps[0]["policy_version"] == 2 and loaded.steps[0]["info"] == {"grasp": 0.5}
    assert loaded.meta["failure_mode"] == "dropped_tube"
    assert loaded.meta["step_period_ns"] == 100_000_000


def test_foxglove_schemas_decode_with_mcap_reader(tmp_path: Path) -> None:
    record = make_record(length=3)
    path = write_episode(tmp_path / "episode_000000.mcap", record, META)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schema_of["/camera/side"] == schema_of["/camera/wrist"] == "foxglove.CompressedImage"
        assert schema_of["/tf"] == "foxglove.FrameTransform"
        assert {schema_of[t] for t in ("/step", "/observation", "/proposals", "/episode")} == {
            "graft.Step",
            "graft.Observation",
            "graft.Proposals",
            "graft.Episode",
        }
        images = list(reader.iter_decoded_messages(topics=["/camera/side"]))
        assert [m.log_time for _, _, m, _ in images] == [0, 100_000_000, 200_000_000, 300_000_000]
        assert all(d.format == "png" and d.frame_id == "side" for _, _, _, d in images)
        assert images[1][3].timestamp.ToNanoseconds() == 100_000_000
        transforms = [d for _, _, _, d in reader.iter_decoded_messages(topics=["/tf"])]
        assert len(transforms) == 4
        tf, state = transforms[2], record.observations[2]["state"]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "ee")
        np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], state[0:3])
        # Foxglove's x, y, z, w from the state's w, x, y, z
        np.testing.assert_allclose([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z], state[3:7])
        steps = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/step"])]
        assert [s["t"] for s in steps] == [0, 1, 2] and len(steps[0]["action"]) == 7


def test_two_open_writers_do_not_mix(tmp_path: Path) -> None:
    a, b = make_record(seed=1, length=3, episode_id="a"), make_record(seed=2, length=3, episode_id="b")
    a.proposals, b.proposals = {}, {}
    writers = [EpisodeLogWriter(tmp_path / f"{r.episode_id}.mcap", {"episode_id": r.episode_id}) for r in (a, b)]
    for t in range(3):
        for w, r in zip(writers, (a, b), strict=True):
            w.write_step(t, r.observations[t], r.actions[t], r.rewards[t], r.interventions[t])
    for w, r in zip(writers, (a, b), strict=True):
        w.write_final_observation(r.observations[-1])
        w.close(terminated=True, truncated=False, success=True, info=r.info)
    for r in (a, b):
        r.is_demonstration = False
        assert_records_equal(r, read_episode(tmp_path / f"{r.episode_id}.mcap").record)


@pytest.mark.parametrize("image_format", ["jpeg", "webp"])
def test_lossy_format_is_an_option(tmp_path: Path, image_format: str) -> None:
    # Camera-like frames (smooth shading and a little sensor noise), where a lossy codec earns its keep.
    record = make_record(length=4)
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:32, 0:32]
    for t, obs in enumerate(record.observations):
        for view in obs["images"]:
            shade = np.stack([128 + 90 * np.sin(xx / 5 + t), 128 + 90 * np.cos(yy / 6), 100 + 3 * (xx + yy)], -1)
            obs["images"][view] = np.clip(shade + rng.normal(0, 4, shade.shape), 0, 255).astype(np.uint8)
    lossless = write_episode(tmp_path / "png.mcap", record, META)
    path = write_episode(tmp_path / "lossy.mcap", record, META, EpisodeLogConfig(image_format=image_format))
    loaded = read_episode(path)
    assert loaded.meta["image_format"] == image_format
    assert len(loaded.record.observations) == len(record.observations)
    errors = []
    for got, sent in zip(loaded.record.observations, record.observations, strict=True):
        for view in VIEWS:
            image = got["images"][view]
            assert image.shape == (32, 32, 3) and image.dtype == np.uint8
            errors.append(np.abs(image.astype(int) - sent["images"][view].astype(int)).mean())
    assert 0 < max(errors) < 8, errors  # close to the frames written, but not bit-exact
    assert path.stat().st_size < lossless.stat().st_size


def test_bad_files_are_reported_and_the_others_load(tmp_path: Path) -> None:
    for i in range(3):
        write_episode(episode_log_path(tmp_path, i), make_record(seed=i, length=4, episode_id=f"ep-{i}"), META)
    write_episode(episode_log_path(tmp_path, 10), make_record(seed=10, length=4, episode_id="ep-10"), META)
    truncated = episode_log_path(tmp_path, 1)
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "episode_000002.mcap"
    garbage.write_bytes(b"definitely not an mcap file" * 50)

    for bad in (truncated, garbage):
        with pytest.raises(EpisodeLogError) as err:
            read_episode(bad)
        assert str(bad) in str(err.value) and err.value.path == bad
        with pytest.raises(EpisodeLogError):
            read_episode_summary(bad)

    records, errors = load_episodes(tmp_path)
    assert [r.episode_id for r in records] == ["ep-0", "ep-10"]
    assert [e.path for e in errors] == [truncated, garbage]
    assert "truncated" in next(e.reason for e in errors if e.path == truncated)
    summaries, errors = load_summaries(tmp_path)
    assert [s.episode_id for s in summaries] == ["ep-0", "ep-10"] and len(errors) == 2


def test_malformed_metadata_is_an_episode_log_error_and_the_others_load(tmp_path: Path) -> None:
    from mcap.writer import Writer

    write_episode(episode_log_path(tmp_path, 0), make_record(seed=0, length=4, episode_id="ep-0"), META)
    not_an_object = episode_log_path(tmp_path, 1)
    with not_an_object.open("wb") as f:
        writer = Writer(f)
        writer.start()
        writer.add_metadata("episode", {"json": "[1, 2]"})
        writer.finish()
    write_episode(episode_log_path(tmp_path, 2), make_record(seed=2, length=4, episode_id="ep-2"), META)
    records, errors = load_episodes(tmp_path)
    assert [r.episode_id for r in records] == ["ep-0", "ep-2"]
    assert [e.path for e in errors] == [not_an_object]
    assert "not a JSON object" in errors[0].reason


def test_corrupt_chunk_is_an_episode_log_error(tmp_path: Path) -> None:
    path = write_episode(tmp_path / "a.mcap", make_record(length=4), META)
    data = bytearray(path.read_bytes())
    middle = len(data) // 3
    data[middle : middle + 64] = bytes(64)  # inside the chunk; footer and summary intact
    path.write_bytes(bytes(data))
    with pytest.raises(EpisodeLogError, match=str(path)):
        read_episode(path)


def test_abandoned_writer_leaves_only_a_partial(tmp_path: Path) -> None:
    write_episode(episode_log_path(tmp_path, 0), make_record(length=3), META)
    record = make_record(seed=1, length=6)
    writer = EpisodeLogWriter(episode_log_path(tmp_path, 1), {"episode_id": "ep-1"})
    for t in range(3):
        writer.write_step(t, record.observations[t], record.actions[t], 0.0, False)
    partial = writer.partial_path
    del writer  # a killed process never calls close
    gc.collect()

    assert partial.exists() and not episode_log_path(tmp_path, 1).exists()
    assert list_episode_logs(tmp_path) == [episode_log_path(tmp_path, 0)]
    assert list_unfinished(tmp_path) == [partial]
    records, errors = load_episodes(tmp_path)
    assert [r.episode_id for r in records] == ["ep-0"] and errors == []
    with pytest.raises(EpisodeLogError, match="never closed"):
        read_episode(partial)


def test_writer_refuses_misuse(tmp_path: Path) -> None:
    record = make_record(length=2)
    path = write_episode(tmp_path / "a.mcap", record, META)
    with pytest.raises(FileExistsError):
        EpisodeLogWriter(path, {"episode_id": "again"})
    with pytest.raises(ValueError, match="episode_id"):
        EpisodeLogWriter(tmp_path / "b.mcap", {"task": "x"})
    with pytest.raises(ValueError, match="length"):
        EpisodeLogWriter(tmp_path / "b.mcap", {"episode_id": "b", "length": 3})
    writer = EpisodeLogWriter(tmp_path / "b.mcap", {"episode_id": "b"})
    with pytest.raises(ValueError, match="in order"):
        writer.write_step(1, record.observations[0], record.actions[0], 0.0, False)
    writer.write_step(0, record.observations[0], record.actions[0], 0.0, False)
    with pytest.raises(ValueError, match="frames 0..0"):
        writer.write_proposals(1, record.proposals[0])
    with pytest.raises(RuntimeError, match="write_final_observation"):
        writer.close(terminated=True, truncated=False)
    writer.discard()
    assert not writer.partial_path.exists() and not (tmp_path / "b.mcap").exists()


def test_update_proposals_replaces_masks(tmp_path: Path) -> None:
    record = make_record()
    path = write_episode(tmp_path / "episode_000000.mcap", record, META)
    rng = np.random.default_rng(99)
    edited = {5: make_proposals(rng), 11: make_proposals(rng)}
    update_proposals(path, edited)

    assert_proposals_equal(read_proposals(path), edited)
    loaded = read_episode(path)
    assert_proposals_equal(loaded.record.proposals, edited)
    record.proposals = edited
    assert_records_equal(record, loaded.record)  # everything else unchanged
    assert read_episode_summary(path).proposal_frames == [5, 11]
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left

    update_proposals(path, {})
    assert read_proposals(path) == {} and read_episode_summary(path).proposal_frames == []
    with pytest.raises(ValueError, match="frame 13"):
        update_proposals(path, {13: make_proposals(rng)})
    with pytest.raises(ValueError, match="views"):
        update_proposals(path, {0: ProposalMasks(np.zeros((3, K, P), np.float32), np.zeros((3, K), bool))})


def test_concurrent_proposal_saves_are_serialised_and_counted(tmp_path: Path) -> None:
    path = write_episode(tmp_path / "episode_000000.mcap", make_record(), META)
    assert proposals_revision(read_episode_summary(path).meta) == 0
    saves, errors = 6, []
    barrier = threading.Barrier(saves)

    def save(i: int) -> None:
        try:
            barrier.wait()
            update_proposals(path, {i: make_proposals(np.random.default_rng(i))})
        except Exception as err:
            errors.append(err)

    threads = [threading.Thread(target=save, args=(i,)) for i in range(saves)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors
    # Every save happened, one after the other: the log is whole and counts them all.
    summary = read_episode_summary(path)
    assert proposals_revision(summary.meta) == saves
    assert len(read_proposals(path)) == 1 and summary.proposal_frames == sorted(read_proposals(path))
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left


def test_a_stale_proposal_save_is_refused_and_changes_nothing(tmp_path: Path) -> None:
    path = write_episode(tmp_path / "episode_000000.mcap", make_record(), META)
    rng = np.random.default_rng(3)
    assert update_proposals(path, {1: make_proposals(rng)}, expected_revision=0) == 1
    before = read_proposals(path)
    with pytest.raises(StaleProposals, match="revision 1"):
        update_proposals(path, {2: make_proposals(rng)}, expected_revision=0)  # loaded before the first save
    assert_proposals_equal(read_proposals(path), before)
    assert update_proposals(path, {2: make_proposals(rng)}, expected_revision=1) == 2
