"""Key expressions: the builders and their validation."""

from __future__ import annotations

import pytest

from teleop_core import keys


def test_builders() -> None:
    assert keys.leader_sample("s1", "mouse-0") == "telescale/s1/leader/mouse-0/sample"
    assert keys.leader_feedback("s1", "mouse-0") == "telescale/s1/leader/mouse-0/feedback"
    assert keys.follower_command("lab_a", "psm1") == "telescale/lab_a/follower/psm1/command"
    assert keys.follower_state("lab_a", "psm1") == "telescale/lab_a/follower/psm1/state"
    assert keys.gateway_status("demo") == "telescale/demo/gateway/status"
    assert keys.task_events("demo") == "telescale/demo/task/events"
    assert keys.alive("demo", "gateway", "gw-1") == "telescale/demo/alive/gateway/gw-1"


def test_wildcards_only_in_subscription_helpers() -> None:
    assert keys.alive_any("demo") == "telescale/demo/alive/**"
    assert keys.session_all("demo") == "telescale/demo/**"


def test_built_keys_are_lowercase_without_edge_slashes() -> None:
    for key in (keys.leader_sample("a", "b"), keys.gateway_status("a"), keys.alive("a", "b", "c")):
        assert key == key.lower()
        assert not key.startswith("/") and not key.endswith("/") and "//" not in key
        assert "*" not in key


def test_check_segment_returns_the_value() -> None:
    assert keys.check_segment("a-b_9", "session") == "a-b_9"
    assert keys.check_segment("x" * 64, "session") == "x" * 64


@pytest.mark.parametrize("bad", ["", "Demo", "a/b", "a b", "*", "**", "a.b", "x" * 65, "é", "a\n"])
def test_bad_segments_are_rejected_naming_what_and_value(bad: str) -> None:
    with pytest.raises(ValueError, match=r"session must be 1-64 characters of \[a-z0-9_-\], got ") as info:
        keys.session_all(bad)
    assert repr(bad) in str(info.value)


@pytest.mark.parametrize(
    ("build", "what"),
    [
        (lambda v: keys.leader_sample("s", v), "leader id"),
        (lambda v: keys.leader_feedback("s", v), "leader id"),
        (lambda v: keys.follower_command("s", v), "follower id"),
        (lambda v: keys.follower_state("s", v), "follower id"),
        (lambda v: keys.alive("s", v, "p"), "role"),
        (lambda v: keys.alive("s", "gateway", v), "process id"),
        (lambda v: keys.gateway_status(v), "session"),
        (lambda v: keys.task_events(v), "session"),
        (lambda v: keys.alive_any(v), "session"),
        (lambda v: keys.leader_sample(v, "ok"), "session"),
    ],
)
def test_each_builder_validates_each_segment(build, what: str) -> None:
    with pytest.raises(ValueError, match=f"^{what} must be"):
        build("Bad/Id")


def test_parse_reads_back_the_keys_built_here() -> None:
    assert keys.parse(keys.leader_sample("s1", "l1")) == keys.KeyParts("s1", "leader", "l1", "sample")
    assert keys.parse(keys.follower_camera("s1", "f1")) == keys.KeyParts("s1", "follower", "f1", "camera")
    assert keys.parse(keys.gateway_status("s1")) == keys.KeyParts("s1", "gateway", "", "status")
    assert keys.parse(keys.task_events("s1")) == keys.KeyParts("s1", "task", "", "events")
    for other in ("elsewhere/s1/leader/l1/sample", "telescale/s1", "telescale/s1/a/b/c/d"):
        assert keys.parse(other) is None


def test_every_device_is_a_wildcard_over_the_process_ids() -> None:
    assert keys.every_device("s1", "leader", "sample") == "telescale/s1/leader/*/sample"
    with pytest.raises(ValueError, match="topic must be"):
        keys.every_device("s1", "leader", "a/b")
