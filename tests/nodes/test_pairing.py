"""emiff_vehicle_node.pairing: newest feature within max_age, wait bounded by wait_ms, order kept (no ROS)."""
from __future__ import annotations

import pytest

from emiff_vehicle_node.pairing import Pairing

MS = 1_000_000


def test_fresh_feature_in_window_is_taken_at_once_newest_first():
    p = Pairing(max_age_ms=100, wait_ms=50)
    p.add_feature(1000 * MS, "old")         # 100 ms before: in the window
    p.add_feature(1060 * MS, "new")         # 60 ms after (VIC-Sync infra may be later)
    p.add_feature(1201 * MS, "too_new")     # 101 ms after: out
    p.add_frame("v", 1100 * MS, now_ns=0)
    [job] = p.ready(now_ns=0)
    assert (job.feature, job.feature_stamp_ns, job.reason, job.waited_ns) == ("new", 1060 * MS, "fused", 0)
    assert p.waiting() == 0


def test_waits_for_a_feature_then_goes_vehicle_only_after_wait_ms():
    p = Pairing(max_age_ms=100, wait_ms=50)
    p.add_frame("v", 1000 * MS, now_ns=0)
    assert p.ready(now_ns=49 * MS) == [] and p.waiting() == 1
    [job] = p.ready(now_ns=50 * MS)
    assert job.feature is None and job.waited_ns == 50 * MS and "after wait" in job.reason
    assert p.waiting() == 0


def test_feature_arriving_during_the_wait_is_used():
    p = Pairing(max_age_ms=100, wait_ms=500)
    p.add_frame("v", 1000 * MS, now_ns=0)
    assert p.ready(10 * MS) == []
    p.add_feature(990 * MS, "f")
    [job] = p.ready(20 * MS)
    assert job.feature == "f" and job.waited_ns == 20 * MS


def test_a_used_feature_is_reused_only_after_the_wait():
    """The previous frame's feature is within max_age at 10 Hz; taking it at once would pair every frame
    with its predecessor's feature while the right one is still being computed."""
    p = Pairing(max_age_ms=200, wait_ms=300)
    p.add_feature(1000 * MS, "f0")
    p.add_frame("v0", 1010 * MS, 0)
    assert p.ready(0)[0].feature == "f0"
    p.add_frame("v1", 1110 * MS, 0)
    assert p.ready(100 * MS) == []          # f0 is in the window but used: wait for f1
    p.add_feature(1105 * MS, "f1")
    assert p.ready(150 * MS)[0].feature == "f1"
    p.add_frame("v2", 1210 * MS, 200 * MS)  # f2 never comes (infra down): f1 re-used after the wait
    [job] = p.ready(500 * MS)
    assert (job.feature, job.reason) == ("f1", "fused (re-used feature)")


def test_frames_leave_in_order_even_if_a_later_one_could_go():
    p = Pairing(max_age_ms=10, wait_ms=100)
    p.add_frame("a", 1000 * MS, 0)
    p.add_frame("b", 2000 * MS, 0)
    p.add_feature(2000 * MS, "fb")          # b could fuse now, but a is still waiting
    assert p.ready(50 * MS) == []
    jobs = p.ready(100 * MS)
    assert [(j.frame, j.feature) for j in jobs] == [("a", None), ("b", "fb")]


def test_queue_full_releases_the_oldest_vehicle_only():
    p = Pairing(max_age_ms=10, wait_ms=1000, max_waiting=2)
    for k in range(3):
        p.add_frame(k, (1000 + 100 * k) * MS, 0)
    jobs = p.ready(0)
    assert [(j.frame, j.reason) for j in jobs] == [(0, "queue full")] and p.waiting() == 2


def test_feature_buffer_is_bounded():
    p = Pairing(max_age_ms=1e6, wait_ms=0, feature_capacity=2)
    for k in range(3):
        p.add_feature(k * MS, f"f{k}")
    assert p.best_feature(0, fresh_only=False)[1] == "f2"
    assert [e[1] for e in p._features] == ["f1", "f2"]


def test_bad_arguments():
    with pytest.raises(ValueError, match="max_age_ms -1"):
        Pairing(max_age_ms=-1, wait_ms=0)
