"""The two hosts of `emiff link`: two network namespaces joined by a veth pair, a tbf rate limit each way.

    hosts = LinkHosts.unique()                # names with this process's pid: runs side by side never collide
    create(hosts, LinkShape(rate_bps=6_000_000, queue_ms=100))
    ...  ns_cmd(hosts.infra_ns, [...])       # a command inside a host
    left = teardown(hosts, pids)              # kill what is still inside, delete both namespaces

Each namespace has `lo` and one end of the veth pair (`DEV`, its own address in NET), a route for
multicast (DDS discovery) on the veth, and, when a rate is given, a root `tbf` qdisc on its veth end:
rate `rate_bps`, burst about 10 ms of the rate (at least 2 full packets), queue limit `queue_ms` of the
rate (at least 16 full packets); packets beyond the queue are dropped, as a saturated radio modem does.
Deleting a namespace destroys its veth end and with it the peer. Needs root and `ip`/`tc` (iproute2).
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass

DEV = "v2x0"
NET_PREFIX = 24
INFRA_IP, VEHICLE_IP = "10.77.0.1", "10.77.0.2"   # private to the two namespaces (no route elsewhere)
FULL_PACKET = 1514                                 # bytes of a 1500-MTU Ethernet frame
_UNITS = {"bit": 1, "kbit": 1_000, "mbit": 1_000_000, "gbit": 1_000_000_000}


class LinkError(Exception):
    """The link could not be set up (not root, no iproute2, a failing ip/tc command); one line saying why."""


@dataclass(frozen=True)
class LinkShape:
    rate_bps: int | None        # None: no limit
    queue_ms: float = 100.0

    def tbf_args(self) -> list[str]:
        rate_Bps = self.rate_bps / 8
        burst = max(int(rate_Bps * 0.010), 2 * FULL_PACKET)
        limit = max(int(rate_Bps * self.queue_ms / 1000), 16 * FULL_PACKET)
        return ["rate", f"{self.rate_bps}bit", "burst", str(burst), "limit", str(limit)]


@dataclass(frozen=True)
class LinkHosts:
    infra_ns: str
    vehicle_ns: str

    @classmethod
    def unique(cls) -> "LinkHosts":
        tag = f"emiff-link-{os.getpid()}-{time.monotonic_ns() % 1_000_000}"
        return cls(f"{tag}-infra", f"{tag}-vehicle")

    def both(self) -> tuple[tuple[str, str], tuple[str, str]]:
        return (self.infra_ns, INFRA_IP), (self.vehicle_ns, VEHICLE_IP)


def parse_rate(text: str) -> int | None:
    """'6mbit' -> 6_000_000 bit/s (tc's units: k = 1000); 'none', 'unlimited' or '0' -> None (no limit)."""
    t = text.strip().lower()
    if t in ("none", "unlimited", "0"):
        return None
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(bit|kbit|mbit|gbit)?", t)
    if m is None or float(m.group(1)) <= 0:
        raise ValueError(f"--rate {text!r}: expected a rate such as 6mbit, 500kbit, 27mbit or 'none'")
    return int(float(m.group(1)) * _UNITS[m.group(2) or "bit"])


def check_permitted() -> None:
    """LinkError unless this process is root and `ip` and `tc` are on PATH."""
    missing = [tool for tool in ("ip", "tc") if shutil.which(tool) is None]
    if missing:
        raise LinkError(f"needs iproute2 ({', '.join(missing)} not found on PATH): install iproute2 and run as root")
    if os.geteuid() != 0:
        raise LinkError("needs root (network namespaces, veth, tc): run it as root, e.g. with sudo")


def _run(cmd: list[str]) -> str:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise LinkError(f"`{' '.join(cmd)}` failed: {(r.stderr or r.stdout).strip() or f'exit {r.returncode}'}")
    return r.stdout


def ns_cmd(ns: str, cmd: list[str]) -> list[str]:
    """`cmd` run inside namespace `ns` (ip netns exec keeps the pid: it execs the command)."""
    return ["ip", "netns", "exec", ns, *cmd]


def create(hosts: LinkHosts, shape: LinkShape) -> None:
    """Both namespaces, the veth pair, addresses, multicast routes and the tbf qdiscs; LinkError on a failure
    (the caller tears down whatever was made)."""
    for ns, _ in hosts.both():
        _run(["ip", "netns", "add", ns])
    _run(["ip", "link", "add", DEV, "netns", hosts.infra_ns, "type", "veth", "peer", "name", DEV,
          "netns", hosts.vehicle_ns])
    for ns, addr in hosts.both():
        _run(["ip", "-n", ns, "addr", "add", f"{addr}/{NET_PREFIX}", "dev", DEV])
        _run(["ip", "-n", ns, "link", "set", "lo", "up"])
        _run(["ip", "-n", ns, "link", "set", DEV, "up"])
        _run(["ip", "-n", ns, "route", "add", "224.0.0.0/4", "dev", DEV])
        if shape.rate_bps is not None:
            _run(["tc", "-n", ns, "qdisc", "add", "dev", DEV, "root", "tbf", *shape.tbf_args()])


def counters(ns: str) -> dict[str, int]:
    """The veth end's counters in `ns`: tx/rx bytes (Ethernet frames) and packets, and tx drops of the qdisc."""
    link = json.loads(_run(["ip", "-n", ns, "-s", "-j", "link", "show", "dev", DEV]))[0]["stats64"]
    out = {"tx_bytes": link["tx"]["bytes"], "tx_packets": link["tx"]["packets"],
           "rx_bytes": link["rx"]["bytes"], "rx_packets": link["rx"]["packets"], "qdisc_drops": 0}
    qd = json.loads(_run(["tc", "-n", ns, "-s", "-j", "qdisc", "show", "dev", DEV]) or "[]")
    out["qdisc_drops"] = sum(int(q.get("drops", 0)) for q in qd)
    out["udp_rcvbuf_errors"] = udp_rcvbuf_errors(ns)
    return out


def udp_rcvbuf_errors(ns: str) -> int:
    """UDP datagrams the namespace's kernel dropped because a socket's receive buffer was full (/proc/net/snmp)."""
    rows = [line.split() for line in _run(["ip", "netns", "exec", ns, "cat", "/proc/net/snmp"]).splitlines()
            if line.startswith("Udp:")]
    return int(dict(zip(rows[0][1:], rows[1][1:])).get("RcvbufErrors", 0)) if len(rows) >= 2 else 0


def existing_namespaces() -> set[str]:
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30)
    return {line.split()[0] for line in r.stdout.splitlines() if line.strip()}


def ns_pids(ns: str) -> list[int]:
    r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=30)
    return [int(p) for p in r.stdout.split()] if r.returncode == 0 else []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not _zombie(pid)


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return False


def teardown(hosts: LinkHosts, pids: list[int], grace_s: float = 3.0) -> dict[str, list]:
    """Kill what still runs inside either namespace (and `pids`), delete both namespaces; returns what is
    left behind: {'namespaces': [...], 'links': [...], 'processes': [...]} (all empty when clean)."""
    ours = {hosts.infra_ns, hosts.vehicle_ns} & existing_namespaces()
    found = {p for ns in ours for p in ns_pids(ns)}
    inside = found | {p for p in pids if _alive(p)}
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in sorted(inside):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and any(_alive(p) for p in inside):
            time.sleep(0.05)
        inside = {p for p in inside if _alive(p)}
        if not inside:
            break
    for ns in sorted(ours):
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
    return left_behind(hosts, sorted(set(pids) | found))


def left_behind(hosts: LinkHosts, pids: list[int]) -> dict[str, list]:
    """Namespaces of this run still listed, veth links named DEV in this (root) namespace, live pids."""
    ns = sorted({hosts.infra_ns, hosts.vehicle_ns} & existing_namespaces())
    links = [line for line in _run(["ip", "-o", "link", "show"]).splitlines() if f" {DEV}@" in line or f" {DEV}:" in line]
    return {"namespaces": ns, "links": links, "processes": sorted(p for p in pids if _alive(p))}
