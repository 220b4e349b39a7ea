"""Start several processes and stop them cleanly: the project's `ros2 launch` (docs/architecture.md#starting-several-processes).

Each process gets its own session (Popen start_new_session=True), so a terminal Ctrl-C reaches only this
launcher, which then stops the children itself in a known order. SIGINT/SIGTERM/SIGHUP handlers only set a
flag (closing the terminal is a clean stop too). Signals go to the child's whole process group. Each child is
started through a few lines of Python that set PR_SET_PDEATHSIG (prctl, through ctypes) to SIGTERM and then
exec the command: if the launcher dies without stopping them (SIGKILL, a crash), the kernel sends every child
SIGTERM, and the nodes and the recorder stop as on Ctrl-C (the recorder finalises its file).
Shutdown starts on the flag or when any child exits: children are stopped in REVERSE start order, each
SIGINT -> wait `int_grace_s` -> SIGTERM -> wait `term_grace_s` -> SIGKILL. The result is every child's
exit code; `exit_status` is 0 only if each one is 0 or -SIGINT (a clean Ctrl-C).

    procs = [Proc("infra", [py, "-m", "emiff_infra_node", "--ros-args", ...], env=env, log=out / "infra.log"), ...]
    codes = Launcher(procs).run()            # {'infra': 0, 'vehicle': 0, ...}
"""
from __future__ import annotations

import os
import signal
import subprocess
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable


@dataclass
class Proc:
    """One child: name, argv, environment (None: inherit), log file for stdout+stderr (None: inherit)."""
    name: str
    cmd: list[str]
    env: dict[str, str] | None = None
    log: Path | None = None
    cwd: str | None = None
    popen: subprocess.Popen | None = field(default=None, repr=False)


# Run in the child before the real command (argv: launcher pid, command...): the parent-death signal survives
# execve; if the launcher is already gone (getppid changed), stop at once rather than run orphaned.
_DIE_WITH_PARENT = (
    "import ctypes, os, signal, sys\n"
    "libc = ctypes.CDLL(None, use_errno=True)\n"
    "if libc.prctl(1, int(signal.SIGTERM), 0, 0, 0) != 0:\n"      # 1 = PR_SET_PDEATHSIG (linux/prctl.h)
    "    sys.exit(f'prctl(PR_SET_PDEATHSIG) failed: errno {ctypes.get_errno()}')\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit('launcher already gone')\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n")


def die_with_parent(cmd: list[str]) -> list[str]:
    """`cmd` wrapped so that the child gets SIGTERM when this process dies (Linux)."""
    import sys
    return [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), *cmd]


def exit_status(codes: dict[str, int | None]) -> int:
    """0 if every child ended with 0 or by our SIGINT, else 1."""
    return 0 if all(c in (0, -signal.SIGINT) for c in codes.values()) else 1


class Launcher:
    def __init__(self, procs: list[Proc], int_grace_s: float = 10.0, term_grace_s: float = 3.0,
                 poll_s: float = 0.1, on_event: Callable[[str], None] | None = None):
        names = [p.name for p in procs]
        if len(set(names)) != len(names):
            raise ValueError(f"Launcher: process names {names} must be distinct")
        self.procs = list(procs)
        self.int_grace_s, self.term_grace_s, self.poll_s = int_grace_s, term_grace_s, poll_s
        self.stop = threading.Event()
        self.on_event = on_event or (lambda _line: None)
        self.first_exit: str | None = None

    def start(self, proc: Proc) -> None:
        out = open(proc.log, "ab") if proc.log is not None else None
        try:
            proc.popen = subprocess.Popen(die_with_parent(proc.cmd), env=proc.env, cwd=proc.cwd, stdout=out,
                                          stderr=subprocess.STDOUT if out else None, start_new_session=True)
        finally:
            if out is not None:
                out.close()  # the child holds its own descriptor
        self.on_event(f"started {proc.name} (pid {proc.popen.pid})")

    def _handle(self, signum, _frame) -> None:
        self.stop.set()

    def run(self, until: Callable[[], bool] | None = None) -> dict[str, int | None]:
        """Start every process, wait for the flag, any exit or `until()`, stop all; returns the exit codes."""
        old = {}
        if threading.current_thread() is threading.main_thread():
            old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
        try:
            for proc in self.procs:
                if self.stop.is_set():
                    break
                self.start(proc)
            while not self.stop.is_set():
                done = [p for p in self.procs if p.popen is not None and p.popen.poll() is not None]
                if done or (until is not None and until()):
                    self.first_exit = done[0].name if done else None
                    break
                self.stop.wait(self.poll_s)
            return self.shutdown()
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    def shutdown(self) -> dict[str, int | None]:
        """Stop the children in reverse start order: SIGINT, then SIGTERM, then SIGKILL."""
        for proc in reversed(self.procs):
            p = proc.popen
            if p is None or p.poll() is not None:
                continue
            for sig, grace in ((signal.SIGINT, self.int_grace_s), (signal.SIGTERM, self.term_grace_s),
                               (signal.SIGKILL, None)):
                try:
                    os.killpg(p.pid, sig)    # the child's own session: its group id is its pid
                except ProcessLookupError:
                    break
                try:
                    p.wait(timeout=grace)
                    break
                except subprocess.TimeoutExpired:
                    self.on_event(f"{proc.name} still running {grace:.0f} s after {sig.name}")
        codes = {proc.name: (proc.popen.wait() if proc.popen is not None else None) for proc in self.procs}
        self.on_event("exit codes " + ", ".join(f"{k}={v}" for k, v in codes.items()))
        return codes
