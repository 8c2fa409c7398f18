"""Overrides of the frozen run config at any depth: they reach their field, and a bad one names itself."""

from __future__ import annotations

import pytest

from graft_core.config import method_config
from graft_core.overrides import apply_overrides, dotted, merged, nested


def test_overrides_reach_their_fields_at_any_depth_and_nothing_else():
    base = method_config("graft")
    cfg = apply_overrides(base, nested({"model.expert.flow_steps": 4, "cache.frames": 100, "learner.lambda_q": 0}))
    assert cfg.model.expert.flow_steps == 4 and cfg.cache.frames == 100
    assert cfg.learner.lambda_q == 0.0 and type(cfg.learner.lambda_q) is float
    assert cfg.model.prefix == base.model.prefix and cfg.replay == base.replay
    assert apply_overrides(base, {"cache": {"frames": None}}).cache.frames is None  # int | None takes None
    tupled = apply_overrides(base, nested({"model.expert.lookahead_steps": [5, 15]}))
    assert tupled.model.expert.lookahead_steps == (5, 15)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"model": {"expert": {"widht": 64}}}, "unknown setting 'model.expert.widht'"),
        ({"learner": {"lambda_q": "high"}}, "setting learner.lambda_q wants a float"),
        ({"cache": {"frames": 1.5}}, "cache.frames"),
        ({"grounding": {"objective": "dice"}}, "setting grounding.objective is one of"),
        ({"replay": 3}, "replay is a section"),
        ({"model": {"expert": {"lookahead_steps": [1, "x"]}}}, r"model.expert.lookahead_steps\[\] wants a int"),
    ],
)
def test_a_bad_override_is_refused_naming_the_setting(overrides, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(method_config("graft"), overrides)


def test_nested_and_merged():
    assert nested({"a.b.c": 1, "a.d": 2, "e": 3}) == {"a": {"b": {"c": 1}, "d": 2}, "e": 3}
    with pytest.raises(ValueError, match="SECTION.NAME"):
        nested({"a..b": 1})
    base = {"a": {"b": 1, "c": 2}}
    assert merged(base, {"a": {"c": 3}, "d": 4}) == {"a": {"b": 1, "c": 3}, "d": 4} and base["a"]["c"] == 2
    assert dotted({"a": {"b": {"c": 1}, "d": 2}, "e": 3}) == {"a.b.c": 1, "a.d": 2, "e": 3}
    assert nested(dotted({"model": {"critic": {"hidden": 512}}})) == {"model": {"critic": {"hidden": 512}}}
