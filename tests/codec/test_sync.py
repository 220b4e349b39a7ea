"""msg_codec.sync.ExactTimeSync: sets complete on equal stamps only; drops are bounded and counted."""
from __future__ import annotations

import threading

import pytest

from msg_codec.sync import ExactTimeSync


def test_completes_only_when_every_key_has_the_same_stamp():
    s = ExactTimeSync(("image", "info", "pose"))
    assert s.add("image", 100, "i100") is None
    assert s.add("info", 100, "c100") is None
    assert s.add("pose", 101, "p101") is None          # other stamp: no match
    m = s.add("pose", 100, "p100")
    assert m is not None and m.stamp_ns == 100
    assert (m["image"], m["info"], m["pose"]) == ("i100", "c100", "p100")
    assert list(m.items) == ["image", "info", "pose"]  # key order, not arrival order
    assert s.matched == 1 and s.dropped == 0
    assert s.pending() == 1                            # 101 still waits (newer than the match)


def test_a_match_gives_up_older_incomplete_stamps_and_reports_them():
    s = ExactTimeSync(("a", "b"))
    s.add("a", 10, 1)
    s.add("b", 20, 2)
    s.add("a", 30, 3)
    m = s.add("b", 30, 4)
    assert m.stamp_ns == 30
    assert s.dropped == 2 and sorted(s.last_dropped) == [(10, ("a",)), (20, ("b",))]
    assert s.pending() == 0
    assert s.add("a", 40, 5) is None and s.last_dropped == []   # reset on each add


def test_queue_is_bounded_oldest_dropped_first():
    s = ExactTimeSync(("a", "b"), queue_size=3)
    for t in range(5):
        s.add("a", t, t)
    assert s.pending() == 3 and s.dropped == 2
    assert s.last_dropped == [(1, ("a",))]
    assert s.add("b", 0, "late") is None                # stamp 0 was dropped: it starts a new slot
    assert s.add("b", 4, "b4").stamp_ns == 4


def test_duplicates_replace_and_are_counted():
    s = ExactTimeSync(("a", "b"))
    s.add("a", 5, "first")
    s.add("a", 5, "second")
    m = s.add("b", 5, "b")
    assert m["a"] == "second" and s.duplicates == 1


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="distinct"):
        ExactTimeSync(("a", "a"))
    with pytest.raises(ValueError, match="queue_size"):
        ExactTimeSync(("a",), queue_size=0)
    with pytest.raises(KeyError, match="unknown key 'z'"):
        ExactTimeSync(("a",)).add("z", 1, None)


def test_thread_safe_under_concurrent_adds():
    s = ExactTimeSync(("a", "b"), queue_size=10_000)
    got = []

    def feed(key):
        for t in range(2000):
            m = s.add(key, t, (key, t))
            if m is not None:
                got.append(m.stamp_ns)
    threads = [threading.Thread(target=feed, args=(k,)) for k in ("a", "b")]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    # no stamp completes twice; a stamp that never completed was given up (and counted) at least once
    assert len(set(got)) == len(got) == s.matched <= 2000
    assert s.dropped >= 2000 - s.matched
