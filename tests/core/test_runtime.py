"""Actor + learner threads on a toy environment: updates, publication, interventions, episode logs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from graft_core.episode_log import load_episodes
from graft_core.learner import Learner
from graft_core.model.policy import GraftPolicy
from graft_core.replay.buffer import ReplayBuffers
from graft_core.replay.windows import episode_windows
from graft_core.runtime.actor import ChunkActor
from graft_core.runtime.interventions import OverrideChannel, SimulatedHuman, check_action
from graft_core.runtime.runtime import AdaptationRuntime, RuntimeConfig
from graft_core.synthetic import synthetic_episode
from tests.core.toy_env import ToyReachEnv
from tests.tiny_config import tiny_run_config


def _runtime(tmp_path, with_human=True, ratio=1.0, handback_after=1, ship_prefix_dtype=None):
    cfg = tiny_run_config("graft")
    torch.manual_seed(0)
    learner_policy = GraftPolicy(cfg.model)
    actor_policy = GraftPolicy(cfg.model)
    actor_policy.load_state_dict(learner_policy.state_dict())
    buffers = ReplayBuffers.from_run_config(cfg)
    rng = np.random.default_rng(0)
    for i in range(2):
        buffers.add_demonstration(
            synthetic_episode(f"demo{i}", 12, cfg.model.prefix, rng, demonstration=True, proposal_every=2)
        )
    learner = Learner(learner_policy, buffers, cfg)
    env = ToyReachEnv(image_size=cfg.model.prefix.image_size)
    human = (
        SimulatedHuman(env.recoverable, env.expert_action, handback_after=handback_after, takeover_after=1)
        if with_human
        else None
    )
    actor = ChunkActor(actor_policy, execute_steps=5)
    runtime = AdaptationRuntime(
        env,
        actor,
        learner,
        tmp_path,
        RuntimeConfig(updates_per_env_step=ratio, ship_prefix_dtype=ship_prefix_dtype),
        human,
        meta={"task": "toy", "method": "graft"},
    )
    return runtime


def test_short_run_learns_publishes_and_logs(tmp_path):
    runtime = _runtime(tmp_path)
    demo_windows_before = runtime.learner.learner.buffers.num_demo
    initial = runtime.actor.policy.trainable_state_dict()
    rows = runtime.run(max_env_steps=60)
    assert runtime.learner.iteration > 0, "the learner never updated"
    assert max(r["policy_version"] for r in rows) > 0, "the actor never used published weights"
    # The actor's weights are the published snapshot it last loaded, not its own starting copy.
    used = runtime.actor.policy_version
    assert used > 0 and used % runtime.learner.learner.cfg.learner.publish_period == 0
    actor_state = runtime.actor.policy.trainable_state_dict()
    assert any(not torch.equal(actor_state[k], initial[k]) for k in actor_state), (
        "the actor still runs its first weights"
    )
    records, errors = load_episodes(tmp_path / "episodes")
    assert not errors and len(records) == len(rows)
    # The simulated human drove exactly the steps where the task said recovery was unlikely: t = 3, 4, 5.
    for record in records:
        assert record.interventions.tolist()[:7] == [False, False, False, True, True, True, False][: record.length]
    # The logs read back with the mcap library itself: every /step message decodes to the record's step.
    with open(sorted((tmp_path / "episodes").glob("*.mcap"))[0], "rb") as f:
        reader = make_reader(f)
        topics = {channel.topic for channel in reader.get_summary().channels.values()}
        steps = [json.loads(message.data) for _, channel, message in reader.iter_messages(topics=["/step"])]
    assert {"/camera/side", "/camera/wrist", "/step", "/tf"} <= topics
    assert len(steps) == records[0].length
    np.testing.assert_allclose([s["action"] for s in steps], records[0].actions, atol=1e-6)
    assert [s["intervention"] for s in steps] == records[0].interventions.tolist()
    # Exactly the windows with an h = 1 step entered the demo buffer beside the demonstrations' windows.
    horizon = runtime.learner.learner.buffers.config.horizon
    intervention_windows = sum(w.has_intervention for r in records for w in episode_windows(r, horizon))
    assert intervention_windows > 0
    assert runtime.learner.learner.buffers.num_demo == demo_windows_before + intervention_windows
    assert (tmp_path / "metrics.jsonl").read_text().count("\n") == len(rows)


def test_pacing_counts_from_a_resumed_learners_iteration(tmp_path):
    runtime = _runtime(tmp_path, ratio=1.0)
    runtime.learner.learner.iteration = 40  # as if resumed from a checkpoint made at iteration 40
    runtime.run(max_env_steps=50)
    start_steps, start_iteration = runtime._pacing_origin
    assert start_iteration == 40
    # The actor waited before each step until the learner had made one update per env step since pacing began.
    assert runtime.learner.iteration >= 40 + (runtime.env_steps - 1 - start_steps)


def test_intervened_episodes_never_count_as_autonomous_success(tmp_path):
    runtime = _runtime(tmp_path, ratio=None, handback_after=100)  # once in, the expert drives to the goal
    rows = runtime.run(max_env_steps=30)
    assert any(row["success"] for row in rows), "no intervened episode succeeded, so the check below is empty"
    for row in rows:
        assert row["intervened"]
        assert not row["autonomous_success"]


def test_override_channel_allows_one_driver_and_validates_actions():
    channel = OverrideChannel()
    assert channel.action({}) is None
    channel.take_over("alice")
    with pytest.raises(PermissionError):
        channel.take_over("bob")
    with pytest.raises(PermissionError):
        channel.command("bob", np.zeros(7))
    channel.command("alice", np.array([0.5, 0, 0, 0, 0, 0, -1.0]))
    assert channel.action({})[0] == 0.5
    held = channel.action({})  # no new command: hold still, keep the gripper closed
    assert held[:6].tolist() == [0.0] * 6 and held[6] == -1.0
    channel.hand_back("alice")
    assert channel.action({}) is None
    with pytest.raises(ValueError, match="shape"):
        check_action(np.zeros(6))
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        check_action(np.full(7, 2.0))


def test_simulated_human_ignores_a_short_flicker_and_steps_in_when_trouble_persists():
    verdicts = iter([True, False, False, True, False, False, False, False, True, True])
    expert = np.full(7, 0.5, dtype=np.float32)
    human = SimulatedHuman(lambda: next(verdicts), lambda obs: expert, handback_after=2, takeover_after=3)
    acted = [human.action({}) is not None for _ in range(10)]
    # two unrecoverable steps pass; the third of a run of four brings the expert in until two good steps
    assert acted == [False, False, False, False, False, False, True, True, True, False]
    assert human.takeovers == 1
    with pytest.raises(ValueError, match="takeover_after"):
        SimulatedHuman(lambda: True, lambda obs: expert, takeover_after=0)


def test_taking_over_holds_the_gripper_the_robot_last_executed():
    channel = OverrideChannel()
    channel.take_over("alice", gripper=-1.0)  # the policy had closed the gripper on a tube
    held = channel.action({})
    assert held[:6].tolist() == [0.0] * 6 and held[6] == -1.0
    channel.hand_back("alice")
    channel.take_over("bob", gripper=0.25)
    assert channel.action({})[6] == pytest.approx(0.25)
    channel.hold_gripper(1.0)  # a new episode: the reset opened it
    assert channel.action({})[6] == 1.0
    with pytest.raises(ValueError, match="finite"):
        channel.take_over("bob", gripper=float("nan"))


class _JudgedEnv(ToyReachEnv):
    """A person's verdict ends each episode at step 4, as the console's LiveEnv reports it."""

    def step(self, action):
        obs, _, _, _, info = super().step(action)
        info = {**info, "success": False, "failure_mode": None}
        if self.steps == 4:
            info = {**info, "failure_mode": "judged failure", "judged_by": "alice"}
        return obs, 0.0, self.steps == 4, False, info


def test_a_verdicts_author_reaches_the_episode_log(tmp_path):
    from graft_core.episode_log import load_summaries, read_episode

    runtime = _runtime(tmp_path, with_human=False, ratio=None)
    runtime.env = _JudgedEnv(image_size=runtime.env.image_size)
    runtime.run(max_env_steps=4)
    summaries, errors = load_summaries(tmp_path / "episodes")
    assert not errors and summaries[0].meta["info"]["judged_by"] == "alice"
    steps = read_episode(summaries[0].path).steps
    assert steps[-1]["info"]["judged_by"] == "alice"
    assert "judged_by" not in steps[0]["info"]


class _HoldingEnv(ToyReachEnv):
    """Records the order of `hold()` and steps; asks once for a reset from inside the hold at step `reset_at`
    (as a person does while the run is paused)."""

    def __init__(self, runtime_ref, reset_at=3, **kw):
        super().__init__(**kw)
        self.calls, self.runtime_ref, self.reset_at, self.asked = [], runtime_ref, reset_at, False

    def hold(self):
        self.calls.append(("hold", self.steps))
        if self.steps == self.reset_at and not self.asked:
            self.asked = True
            self.runtime_ref[0].request_reset()

    def step(self, action):
        self.calls.append(("step", self.steps))
        return super().step(action)


class _Watcher:
    """An intervener that never acts but sees when the runtime chooses each action."""

    def __init__(self, env):
        self.env = env

    def reset(self):
        pass

    def action(self, obs):
        self.env.calls.append(("choose", self.env.steps))
        return None


def test_the_runtime_holds_before_choosing_and_a_reset_during_the_hold_takes_effect(tmp_path):
    runtime = _runtime(tmp_path, with_human=False, ratio=None)
    ref = []
    env = _HoldingEnv(ref, image_size=runtime.env.image_size)
    runtime.env, runtime.intervener = env, _Watcher(env)
    ref.append(runtime)
    row = runtime.run_episode(seed=0)
    # hold, then choose, then step: an action is never chosen before a pause and executed after it.
    assert env.calls[:6] == [("hold", 0), ("choose", 0), ("step", 0), ("hold", 1), ("choose", 1), ("step", 1)]
    # The reset asked for during the hold at step 3 ended the episode there, without another step.
    assert env.calls[-1] == ("hold", 3) and row["length"] == 3 and row["failure_mode"] == "reset"


def test_a_reset_during_the_hold_before_an_episodes_first_step_is_dropped_and_the_runtime_holds_again(tmp_path):
    # The episode is already fresh, so there is nothing to end; but the hold must be asked again before an
    # action is chosen: a paused run that is woken for the reset stays paused, no step taken.
    runtime = _runtime(tmp_path, with_human=False, ratio=None)
    ref = []
    env = _HoldingEnv(ref, reset_at=0, image_size=runtime.env.image_size)
    runtime.env, runtime.intervener = env, _Watcher(env)
    ref.append(runtime)
    row = runtime.run_episode(seed=0)
    assert env.calls[:4] == [("hold", 0), ("hold", 0), ("choose", 0), ("step", 0)]
    assert row["failure_mode"] != "reset" and not runtime._reset_request.is_set()


class _StalledLearner:
    """A learner link whose learner is ready but makes no updates (a paused or very slow one)."""

    def __init__(self, inner):
        self.inner, self.publisher, self.iteration, self.error = inner, inner.publisher, 0, None

    def ready(self):
        return True

    def __getattr__(self, name):  # episodes, checkpoints and stats go to the real link
        return getattr(self.inner, name)


def test_the_loop_waits_for_a_stalled_learner_counts_the_wait_and_a_reset_ends_it(tmp_path):
    import threading
    import time

    runtime = _runtime(tmp_path, with_human=False, ratio=0.5)
    runtime.learner = _StalledLearner(runtime.learner)
    assert runtime.pacing() == {"updates_per_env_step": 0.5, "held_s": 0.0, "held_share": 0.0}
    rows = []
    worker = threading.Thread(target=lambda: rows.append(runtime.run_episode(seed=0)), daemon=True)
    worker.start()
    time.sleep(0.5)
    # The first step owed no update; the second owes one the learner never makes, so the loop waits there.
    assert worker.is_alive() and runtime.env_steps == 1
    runtime.request_reset()
    worker.join(10)
    assert not worker.is_alive() and rows[0]["length"] == 1 and rows[0]["failure_mode"] == "reset"
    pacing = runtime.pacing()
    assert pacing["held_s"] >= 0.4 and 0.5 < pacing["held_share"] <= 1.0


def test_an_unpaced_run_reports_no_pacing(tmp_path):
    assert _runtime(tmp_path, ratio=None).pacing() is None
