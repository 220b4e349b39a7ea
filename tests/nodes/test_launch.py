"""emiff_cli.launch: reverse-order shutdown INT -> TERM -> KILL, exit codes, Ctrl-C of the launcher itself.
Children are tiny Python scripts that log what they receive (no ROS)."""
from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

from emiff_cli.launch import Launcher, Proc, exit_status

CHILD = textwrap.dedent("""
    import signal, sys, time
    name, mode, log = sys.argv[1], sys.argv[2], sys.argv[3]
    def note(text):
        with open(log, "a") as f:
            f.write(f"{name} {text}\\n")
    def on_int(*_):
        note("INT")
        if mode == "clean":
            sys.exit(0)
    signal.signal(signal.SIGINT, on_int)
    if mode == "stubborn":
        signal.signal(signal.SIGTERM, lambda *_: note("TERM"))   # ignores INT and TERM: needs KILL
    note("up")
    if mode == "exit3":
        time.sleep(0.5)
        sys.exit(3)
    while True:
        time.sleep(0.05)
""")


def procs(tmp_path, modes: dict[str, str]) -> list[Proc]:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    return [Proc(n, [sys.executable, str(script), n, m, str(tmp_path / "events.log")]) for n, m in modes.items()]


def events(tmp_path) -> list[str]:
    return (tmp_path / "events.log").read_text().split("\n")[:-1]


def wait_up(tmp_path, n: int) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if (tmp_path / "events.log").exists() and sum(e.endswith(" up") for e in events(tmp_path)) >= n:
            return
        time.sleep(0.05)
    raise AssertionError("children did not start")


def test_a_child_exit_stops_the_others_in_reverse_order(tmp_path):
    ps = procs(tmp_path, {"a": "clean", "b": "clean", "c": "exit3", "d": "clean"})
    launcher = Launcher(ps, int_grace_s=10)
    codes = launcher.run()
    assert launcher.first_exit == "c"
    assert codes == {"a": 0, "b": 0, "c": 3, "d": 0}
    assert exit_status(codes) == 1                          # a child failed
    assert [e for e in events(tmp_path) if e.endswith("INT")] == ["d INT", "b INT", "a INT"]


def test_stubborn_child_gets_term_then_kill(tmp_path):
    ps = procs(tmp_path, {"stubborn": "stubborn", "quick": "exit3"})
    launcher = Launcher(ps, int_grace_s=0.5, term_grace_s=0.5)
    codes = launcher.run()
    assert codes["stubborn"] == -signal.SIGKILL
    got = [e for e in events(tmp_path) if not e.endswith("up")]
    assert got == ["stubborn INT", "stubborn TERM"]


def test_ctrl_c_of_the_launcher_is_a_clean_stop(tmp_path):
    """SIGINT to the launcher process: children (own sessions) are stopped by it, exit status 0."""
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(tmp_path)!r})
        from emiff_cli.launch import Launcher, exit_status
        from test_children import make
        codes = Launcher(make()).run()
        print(codes)
        sys.exit(exit_status(codes))
    """))
    (tmp_path / "test_children.py").write_text(textwrap.dedent(f"""
        import sys
        from emiff_cli.launch import Proc
        def make():
            return [Proc(n, [sys.executable, {str(tmp_path / 'child.py')!r}, n, "clean", {str(tmp_path / 'events.log')!r}])
                    for n in ("x", "y")]
    """))
    (tmp_path / "child.py").write_text(CHILD)
    launcher = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    wait_up(tmp_path, 2)
    launcher.send_signal(signal.SIGINT)
    out, _ = launcher.communicate(timeout=60)
    assert launcher.returncode == 0, out
    assert "{'x': 0, 'y': 0}" in out
    assert [e for e in events(tmp_path) if e.endswith("INT")] == ["y INT", "x INT"]   # each child once, reverse order


def test_exit_status_counts_sigint_as_clean():
    assert exit_status({"a": 0, "b": -signal.SIGINT}) == 0
    assert exit_status({"a": 0, "b": -signal.SIGTERM}) == 1
    assert exit_status({"a": 1}) == 1
