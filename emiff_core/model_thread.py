"""One thread that owns all torch work of a node: loading, warm-up and every frame.

Why: torch's CPU kernels run on an OpenMP team that belongs to the *calling* thread. A model loaded in
one thread and run in another (an executor's worker), or run from whichever executor thread is free,
keeps several teams alive; their idle threads spin against the working one on a 2-core host. Measured
(docs/realtime.md): the vehicle half took 1.6x its plain-process time inside a node whose model was loaded
in the main thread and run from a MultiThreadedExecutor; on one thread it matched the plain process.

So a node builds its model inside `ModelThread(load)` and hands it frames with `submit(fn, *args)`: the
jobs run one at a time, in the order given, on that one thread. The node's executor thread only does
the ROS side (subscriptions, pairing, timers) and never touches torch.
"""
from __future__ import annotations

import threading
from collections import deque
from typing import Any, Callable

_STOP = object()


class ModelThread:
    """ModelThread(load) -> a started thread whose first act is `model = load()` (exceptions re-raised here).

    submit(fn, *args): run fn(model, *args) on the thread, FIFO; returns at once. An exception fn lets out
    stops the thread; check() re-raises it in the owner's thread (a node calls it from a timer, so the
    process ends with the traceback instead of hanging without a model).
    submit_ahead(fn, *args): work that may be done ahead (a frame's stages computed while it waits for its
    partner): run only while no submit() job waits, FIFO, at most `ahead_max` kept (the oldest dropped),
    and dropped at close. Its fn must expect to be overtaken (the frame may have run already).
    call(fn, *args): like submit, but waits and returns fn's result (or raises its exception).
    close(): finish the queued submit() jobs, then stop (idempotent)."""

    def __init__(self, load: Callable[[], Any], name: str = "model", threads: int = 0, ahead_max: int = 8):
        self._jobs: deque = deque()
        self._ahead: deque = deque(maxlen=ahead_max)
        self._cond = threading.Condition()
        self._loaded = threading.Event()
        self._error: Exception | None = None     # from load(): re-raised by the constructor
        self.error: Exception | None = None      # from a submitted job: the thread has stopped
        self.model: Any = None
        self._thread = threading.Thread(target=self._main, args=(load, threads), name=name, daemon=True)
        self._thread.start()
        self._loaded.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error

    def _next(self):
        with self._cond:
            while not self._jobs and not self._ahead:
                self._cond.wait()
            return self._jobs.popleft() if self._jobs else self._ahead.popleft()

    def _main(self, load: Callable[[], Any], threads: int) -> None:
        try:
            if threads > 0:
                import torch
                torch.set_num_threads(threads)     # on this thread: the team that will run the model
            self.model = load()
        except Exception as e:  # noqa: BLE001 - handed to the constructor's caller, which re-raises it
            self._error = e
            self._loaded.set()
            return
        self._loaded.set()
        while True:
            job = self._next()
            if job is _STOP:
                return
            fn, args = job
            try:
                fn(self.model, *args)              # fn handles its expected errors (a node logs them)
            except Exception as e:  # noqa: BLE001 - a bug: the owner re-raises it (check()) rather than hang
                self.error = e
                return

    def _put(self, queue_: deque, item) -> None:
        with self._cond:
            queue_.append(item)
            self._cond.notify()

    def submit(self, fn: Callable, *args) -> None:
        self._put(self._jobs, (fn, args))

    def submit_ahead(self, fn: Callable, *args) -> None:
        self._put(self._ahead, (fn, args))

    def call(self, fn: Callable, *args) -> Any:
        box: list = []
        ev = threading.Event()

        def run(model, *a):
            try:
                box.append((True, fn(model, *a)))
            except Exception as e:  # noqa: BLE001 - re-raised below, in the caller's thread
                box.append((False, e))
            finally:
                ev.set()
        self.submit(run, *args)
        ev.wait()
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def check(self) -> None:
        """Re-raise the exception that stopped the thread, if any."""
        if self.error is not None:
            raise RuntimeError(f"model thread stopped: {type(self.error).__name__}: {self.error}") from self.error

    def pending(self) -> int:
        """submit() jobs queued and not yet started."""
        with self._cond:
            return len(self._jobs)

    def close(self, timeout_s: float = 30.0) -> None:
        if self._thread.is_alive():
            with self._cond:
                self._ahead.clear()
            self._put(self._jobs, _STOP)
            self._thread.join(timeout_s)

    @property
    def ident(self) -> int | None:
        return self._thread.ident
