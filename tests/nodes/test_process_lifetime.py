"""The launcher's children die with it: SIGHUP (terminal closed) is a clean stop, SIGKILL of the launcher makes
the kernel send each child SIGTERM (PR_SET_PDEATHSIG). Shared-memory files of a SIGKILLed ROS process are
removed when `emiff demo` starts next."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EMIFF = str(Path(sys.executable).with_name("emiff"))
CHILD = textwrap.dedent("""
    import os, signal, sys, time
    name, log = sys.argv[1], sys.argv[2]
    def note(text):
        with open(log, "a") as f:
            f.write(f"{name} {text}\\n")
    def stop(signum, _):
        note(signal.Signals(signum).name)
        sys.exit(0)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, stop)
    note(f"up {os.getpid()}")
    while True:
        time.sleep(0.05)
""")
LAUNCHER = textwrap.dedent("""
    import sys
    sys.path.insert(0, {repo!r})
    from emiff_cli.launch import Launcher, Proc, exit_status
    procs = [Proc(n, [sys.executable, {child!r}, n, {log!r}]) for n in ("a", "b")]
    codes = Launcher(procs).run()
    print(codes, flush=True)
    sys.exit(exit_status(codes))
""")


def start_launcher(tmp_path: Path) -> tuple[subprocess.Popen, Path]:
    (tmp_path / "child.py").write_text(CHILD)
    log = tmp_path / "events.log"
    (tmp_path / "run.py").write_text(LAUNCHER.format(repo=str(REPO), child=str(tmp_path / "child.py"), log=str(log)))
    return subprocess.Popen([sys.executable, str(tmp_path / "run.py")], stdout=subprocess.PIPE, text=True), log


def child_pids(log: Path, n: int = 2) -> dict[str, int]:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        lines = log.read_text().splitlines() if log.exists() else []
        ups = {l.split()[0]: int(l.split()[2]) for l in lines if " up " in l}
        if len(ups) >= n:
            return ups
        time.sleep(0.05)
    raise AssertionError("children did not start")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def wait_gone(pids, timeout_s: float = 60) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


def test_sighup_of_the_launcher_stops_every_child(tmp_path):
    launcher, log = start_launcher(tmp_path)
    pids = child_pids(log)
    launcher.send_signal(signal.SIGHUP)
    out, _ = launcher.communicate(timeout=60)
    assert launcher.returncode == 0 and "{'a': 0, 'b': 0}" in out, (launcher.returncode, out)
    assert wait_gone(pids.values()) == []
    assert sorted(l for l in log.read_text().splitlines() if "SIG" in l) == ["a SIGINT", "b SIGINT"]


def test_sigkill_of_the_launcher_terminates_its_children(tmp_path):
    launcher, log = start_launcher(tmp_path)
    pids = child_pids(log)
    launcher.kill()
    launcher.wait(timeout=30)
    assert wait_gone(pids.values()) == [], "children outlived a SIGKILLed launcher"
    assert sorted(l for l in log.read_text().splitlines() if "SIG" in l) == ["a SIGTERM", "b SIGTERM"]


def _locks() -> dict[str, bool]:
    from msg_codec.shm_clean import SHM, _LOCK, _owner_alive
    return {n: _owner_alive(SHM / n) for n in os.listdir(SHM) if _LOCK.match(n)}


@pytest.mark.ros
def test_demo_start_removes_the_shm_files_of_a_killed_process(ros_domain, tmp_path):
    before = set(_locks())
    proc = subprocess.Popen([EMIFF, "record", "/emiff_test/nothing", "-o", str(tmp_path / "x.mcap"),
                             "--discover-timeout", "300"], env=ros_domain, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while True:                      # its participant's segment and port files, locked by it
            mine = {n for n, live in _locks().items() if live and n not in before}
            if mine:
                time.sleep(1.0)
                mine = {n for n, live in _locks().items() if live and n not in before}
                break
            assert time.monotonic() < deadline and proc.poll() is None, "no shared-memory segment appeared"
            time.sleep(0.1)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    dead = {n for n in mine if not _locks().get(n, True)}
    assert dead, "the killed process left no unlocked segment"
    shm = Path("/dev/shm")
    assert all((shm / n).exists() and (shm / n[:-3]).exists() for n in dead)
    r = subprocess.run([EMIFF, "demo", "--data", str(tmp_path / "no_data"), "--checkpoint", str(tmp_path / "none.pt"),
                        "--out", str(tmp_path / "out")], env=ros_domain, capture_output=True, text=True, timeout=300)
    assert "shared-memory files of dead processes" in r.stderr, r.stderr
    assert not any((shm / n).exists() or (shm / n[:-3]).exists() for n in dead), dead


def test_shm_clean_never_touches_a_live_segment(tmp_path):
    import fcntl
    from msg_codec.shm_clean import clean_dead_segments
    for base in ("fastrtps_0123456789abcdef", "fastrtps_fedcba9876543210", "fastrtps_port12345"):
        (tmp_path / base).write_bytes(b"x" * 100)
        (tmp_path / f"{base}_el").write_bytes(b"")
    (tmp_path / "sem.fastrtps_port12345_mutex").write_bytes(b"m")
    (tmp_path / "unrelated_el").write_bytes(b"")
    with open(tmp_path / "fastrtps_0123456789abcdef_el", "rb") as held:   # a live owner holds its lock
        fcntl.flock(held, fcntl.LOCK_EX)
        removed, freed = clean_dead_segments(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fastrtps_0123456789abcdef", "fastrtps_0123456789abcdef_el",
                                                          "unrelated_el"]
    assert (removed, freed) == (5, 201)
