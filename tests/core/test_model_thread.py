"""ModelThread: load, warm-up and every job on one thread, in order; errors reach the owner."""
from __future__ import annotations

import threading

import pytest
import torch

from emiff_core.model_thread import ModelThread


def test_load_and_jobs_run_on_one_thread_in_order():
    seen = []

    def load():
        seen.append(("load", threading.get_ident(), torch.get_num_threads()))
        return torch.nn.Linear(3, 2)

    mt = ModelThread(load, threads=1)
    done = threading.Event()
    for k in range(5):
        mt.submit(lambda model, k=k: seen.append((k, threading.get_ident(), model(torch.ones(1, 3)).shape)))
    mt.submit(lambda model: done.set())
    assert done.wait(30)
    assert mt.call(lambda model, x: model(x).shape, torch.ones(4, 3)) == (4, 2)
    mt.close()
    idents = {s[1] for s in seen}
    assert idents == {mt.ident} and mt.ident != threading.get_ident()
    assert [s[0] for s in seen] == ["load", 0, 1, 2, 3, 4]
    assert seen[0][2] == 1                       # torch threads set on the model thread before loading


def test_load_error_is_raised_by_the_constructor():
    def load():
        raise ValueError("parameter checkpoint: no such file")
    with pytest.raises(ValueError, match="no such file"):
        ModelThread(load)


def test_call_reraises_and_a_failed_job_stops_the_thread_for_check():
    mt = ModelThread(lambda: 1)
    with pytest.raises(ZeroDivisionError):
        mt.call(lambda model: model / 0)
    mt.check()                                   # call() boxed its error: the thread is still fine
    mt.submit(lambda model: [][model])           # IndexError out of a submitted job: a bug
    mt._thread.join(30)
    with pytest.raises(RuntimeError, match="model thread stopped: IndexError"):
        mt.check()


def test_work_ahead_runs_only_when_no_frame_waits_and_is_bounded():
    import time
    gate, seen = threading.Event(), []
    mt = ModelThread(lambda: None, ahead_max=3)
    mt.submit(lambda model: gate.wait(30))          # hold the thread while the queues fill
    for k in range(4):
        mt.submit_ahead(lambda model, k=k: seen.append(("ahead", k)))
    mt.submit(lambda model: seen.append(("frame", 0)))
    gate.set()
    t0 = time.monotonic()
    while len(seen) < 4 and time.monotonic() - t0 < 30:
        time.sleep(0.01)
    mt.close()
    # the frame first, although queued last; of the four ahead jobs the newest three (ahead_max=3), in order
    assert seen == [("frame", 0), ("ahead", 1), ("ahead", 2), ("ahead", 3)]


def test_close_drops_work_ahead_but_finishes_frames():
    gate, seen = threading.Event(), []
    mt = ModelThread(lambda: None)
    mt.submit(lambda model: gate.wait(30))
    mt.submit_ahead(lambda model: seen.append("ahead"))
    mt.submit(lambda model: seen.append("frame"))
    threading.Timer(0.2, gate.set).start()
    mt.close()
    assert seen == ["frame"]
