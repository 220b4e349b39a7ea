"""What crosses the link, packet by packet: an AF_PACKET capture on the vehicle host's veth end, RTPS-aware.

    ip netns exec NS python -m emiff_cli.link_wire v2x0 OUT.json --domain 29     # until SIGINT/SIGTERM

Every Ethernet frame seen on the device (both directions; the kernel's receive timestamp) is counted by
direction ("in": infrastructure -> vehicle, "out": vehicle -> infrastructure) and class:
  - discovery: UDP to the SPDP multicast port or a participant's metatraffic port (SPDP, SEDP, liveliness);
  - data / resent: user-traffic datagrams carrying DATA or DATA_FRAG submessages, "resent" when every
    sample fragment in them had been seen before (a retransmission);
  - control: other user-traffic datagrams (HEARTBEAT, ACKNACK, NACK_FRAG, GAP);
  - other: ARP, IPv6, anything not UDP.
IP fragments after the first are counted with their datagram. Bytes are Ethernet frame lengths, the unit of
the veth counters. Per writer (GUID) the data bytes are summed, and topic names come from the SEDP
announcements seen on the wire (PID_TOPIC_NAME, PID_ENDPOINT_GUID). Per user sample (writer, sequence number)
the capture records header.stamp (the first 8 bytes of the CDR payload after the encapsulation header),
the source timestamp of the DATA (INFO_TS) and when its last fragment arrived: feature latency on the wire.
Bytes on the wire are untrusted: every offset is checked against the packet length before it is read.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import struct
import sys
import threading
from collections import defaultdict

ETH_P_ALL, PACKET_OUTGOING, SO_TIMESTAMPNS, SO_RCVBUFFORCE = 0x0003, 4, 35, 33
SOL_PACKET, PACKET_STATISTICS = 263, 6
DATA, DATA_FRAG, INFO_TS, INFO_DST = 0x15, 0x16, 0x09, 0x0E
ACKNACK, NACK_FRAG, HEARTBEAT, GAP = 0x06, 0x12, 0x07, 0x08
PID_SENTINEL, PID_TOPIC_NAME, PID_ENDPOINT_GUID = 0x0001, 0x0005, 0x005A
BIN_NS = 100_000_000        # bytes are kept per 100 ms, so a run can sum the window it measured


def ports(domain: int) -> tuple[int, int]:
    """(SPDP multicast port, first port of the participant range) of the RTPS port mapping (PB 7400, DG 250)."""
    return 7400 + 250 * domain, 7400 + 250 * domain + 10


class Capture:
    """Counters fed one Ethernet frame at a time (`add`); `report()` is plain JSON data."""

    def __init__(self, domain: int):
        self.spdp_port, self.unicast_base = ports(domain)
        self.bytes = defaultdict(lambda: defaultdict(int))       # "in/data" -> {100 ms bin: bytes}
        self.packets = defaultdict(lambda: defaultdict(int))
        self.by_writer = defaultdict(lambda: defaultdict(int))   # (direction, writer GUID) -> {bin: data bytes}
        self.topics: dict[str, str] = {}         # writer GUID hex -> topic name (from SEDP)
        self.samples: dict[tuple[str, int, int], dict] = {}
        self._datagrams: dict[tuple, tuple] = {}   # (src, dst, ip id) -> (key, samples to complete, writer)
        self.dropped = 0                           # frames the kernel could not hand to the capture (its statistics)

    # -- frames and datagrams ---------------------------------------------------------------------------
    def add(self, frame: bytes, outgoing: bool, t_ns: int) -> None:
        direction = "out" if outgoing else "in"
        n = len(frame)
        if len(frame) < 34 or frame[12:14] != b"\x08\x00" or frame[23] != 17:
            self._count(f"{direction}/other", n, t_ns // BIN_NS)
            return
        ihl = (frame[14] & 0x0F) * 4
        flags_off = struct.unpack_from("!H", frame, 20)[0]
        more, offset = bool(flags_off & 0x2000), flags_off & 0x1FFF
        dkey = (frame[26:30], frame[30:34], frame[18:20])
        if offset == 0:
            key, done, writer = self._first(frame, 14 + ihl, direction)
            if more:
                self._datagrams[dkey] = (key, done, writer)
        else:
            key, done, writer = self._datagrams.get(dkey, (f"{direction}/other", [], None))
            if not more:
                self._datagrams.pop(dkey, None)
        b = t_ns // BIN_NS
        self._count(key, n, b)
        if writer is not None:
            self.by_writer[(direction, writer)][b] += n
        if not more:
            for sample in done:
                sample.setdefault("complete_ns", t_ns)

    def _count(self, key: str, n: int, b: int) -> None:
        self.bytes[key][b] += n
        self.packets[key][b] += 1

    def _first(self, frame: bytes, udp: int, direction: str) -> tuple[str, list, str | None]:
        """(class, samples it completes, its data writer) of a datagram from its first IP fragment."""
        if len(frame) < udp + 8:
            return f"{direction}/other", [], None
        dport = struct.unpack_from("!H", frame, udp + 2)[0]
        rtps = memoryview(frame)[udp + 8:]
        meta = dport == self.spdp_port or (dport >= self.unicast_base and (dport - self.unicast_base) % 2 == 0)
        if len(rtps) < 20 or bytes(rtps[:4]) != b"RTPS":
            return f"{direction}/other", [], None
        writers, done, new = self._rtps(bytes(rtps), meta, dport)
        if meta:
            return f"{direction}/discovery", [], None
        if writers:
            return f"{direction}/{'data' if new else 'resent'}", done, min(writers)
        return f"{direction}/control", [], None

    # -- RTPS ----------------------------------------------------------------------------------------------
    def _rtps(self, m: bytes, meta: bool, dport: int) -> tuple[set, list, bool]:
        """Walk the submessages: (writer GUIDs of data submessages, samples completed here, any new fragment)."""
        prefix, pos, src_ts = m[8:20], 20, None
        writers, done, new = set(), [], False
        while pos + 4 <= len(m):
            sid, flags = m[pos], m[pos + 1]
            end = "<" if flags & 1 else ">"
            length = struct.unpack_from(end + "H", m, pos + 2)[0]
            body = pos + 4
            stop = len(m) if length == 0 else min(body + length, len(m))
            if sid == INFO_TS and not flags & 2 and stop - body >= 8:
                sec, frac = struct.unpack_from(end + "iI", m, body)
                src_ts = sec * 1_000_000_000 + (frac * 1_000_000_000 >> 32)
            elif sid in (DATA, DATA_FRAG) and stop - body >= 20:
                guid = (prefix + m[body + 8:body + 12]).hex()
                if meta:
                    self._sedp(m, body, stop, end, flags)
                else:
                    writers.add(guid)
                    got = self._sample(m, sid, body, stop, end, flags, guid, src_ts, dport)
                    if got is not None:
                        fresh, sample = got
                        new |= fresh
                        if sample is not None:
                            done.append(sample)
            if length == 0:
                break
            pos = body + length
        return writers, done, new

    def _payload_start(self, m: bytes, body: int, stop: int, end: str, flags: int) -> int:
        """Offset of the serialized payload after the inline QoS (flag Q), or -1 when malformed."""
        start = body + 4 + struct.unpack_from(end + "H", m, body + 2)[0]
        if flags & 2:
            while start + 4 <= stop:
                pid, plen = struct.unpack_from(end + "HH", m, start)
                start += 4 + plen
                if pid == PID_SENTINEL:
                    break
            else:
                return -1
        return start if start <= stop else -1

    def _sample(self, m, sid, body, stop, end, flags, guid, src_ts, dport):
        """Record a DATA / DATA_FRAG of a user writer; (new fragments?, sample if it completed here). A sample
        is kept per destination port (one reader participant): a copy to a second reader is no resend."""
        if guid[-2:] not in ("02", "03"):      # user-defined writers only (builtin: 0xc2, 0xc3, ...)
            return None
        hi, lo = struct.unpack_from(end + "iI", m, body + 12)
        sn = (hi << 32) | lo
        s = self.samples.setdefault((guid, sn, dport), {"writer": guid, "sn": sn, "port": dport, "frags": set(), "need": 1})
        if src_ts is not None:
            s.setdefault("source_ns", src_ts)
        first = True
        if sid == DATA_FRAG:
            if stop - body < 32:
                return None
            start, count, fsize, ssize = struct.unpack_from(end + "IHHI", m, body + 20)
            if fsize == 0 or count == 0:
                return None
            s["need"], s["bytes"] = -(-ssize // fsize), ssize
            nums = set(range(start, start + count))
            first = 1 in nums
        else:
            nums = {1}
        fresh = bool(nums - s["frags"])
        s["frags"] |= nums
        flag_data = (flags & 4) if sid == DATA else True      # DATA: D flag; DATA_FRAG always carries data
        if first and flag_data and "stamp_ns" not in s:
            p = self._payload_start(m, body, stop, end, flags)
            if 0 <= p and p + 12 <= len(m):
                enc = ">" if m[p + 1] in (0, 2) else "<"
                sec, nsec = struct.unpack_from(enc + "iI", m, p + 4)
                s["stamp_ns"] = sec * 1_000_000_000 + nsec
        complete = len(s["frags"]) >= s["need"] and "complete_ns" not in s and fresh
        return fresh, (s if complete else None)

    def _sedp(self, m, body, stop, end, flags) -> None:
        """Topic name of an endpoint from an SEDP DATA (parameter list: PID_ENDPOINT_GUID, PID_TOPIC_NAME)."""
        p = self._payload_start(m, body, stop, end, flags)
        if p < 0 or p + 4 > stop:
            return
        pe = "<" if m[p + 1] & 1 else ">"
        pos, guid, topic = p + 4, None, None
        while pos + 4 <= stop:
            pid, plen = struct.unpack_from(pe + "HH", m, pos)
            val = m[pos + 4:pos + 4 + plen]
            if pid == PID_SENTINEL or len(val) < plen:
                break
            if pid == PID_ENDPOINT_GUID and plen >= 16:
                guid = val[:16].hex()
            elif pid == PID_TOPIC_NAME and plen >= 4:
                n = struct.unpack_from(pe + "I", val, 0)[0]
                topic = val[4:4 + n].rstrip(b"\x00").decode("utf-8", "replace") if 4 + n <= plen else None
            pos += 4 + plen
        if guid and topic:
            self.topics[guid] = topic

    def _by_topic(self) -> dict[str, dict[int, int]]:
        """'in rt/infrastructure/emiff/feature' -> {bin: bytes}: writers of one topic and direction summed."""
        out: dict[str, dict[int, int]] = defaultdict(lambda: defaultdict(int))
        for (direction, w), bins in self.by_writer.items():
            for b, n in bins.items():
                out[f"{direction} {self.topics.get(w, w)}"][b] += n
        return out

    def report(self) -> dict:
        samples = [{"topic": self.topics.get(s["writer"], s["writer"]), "sn": s["sn"], "port": s["port"],
                    "stamp_ns": s.get("stamp_ns"),
                    "source_ns": s.get("source_ns"), "complete_ns": s.get("complete_ns"), "bytes": s.get("bytes"),
                    "fragments": s["need"]} for s in self.samples.values()]
        return {"bin_ns": BIN_NS, "capture_dropped": self.dropped, "bytes": _plain(self.bytes), "packets": _plain(self.packets), "topics": self.topics,
                "data_bytes_by_topic": _plain(self._by_topic()),
                "samples": samples}


def _plain(binned: dict) -> dict[str, dict[str, int]]:
    return {k: {str(b): n for b, n in bins.items()} for k, bins in binned.items()}


def window_sum(binned: dict[str, dict[str, int]], bin_ns: int, t0_ns: int, t1_ns: int) -> dict[str, int]:
    """Per key, the sum over the 100 ms bins that lie in [t0_ns, t1_ns] (bins are named by t // bin_ns)."""
    lo, hi = t0_ns // bin_ns, t1_ns // bin_ns
    return {k: sum(n for b, n in bins.items() if lo <= int(b) <= hi) for k, bins in binned.items()}


def capture(dev: str, cap: Capture, stop: threading.Event) -> None:
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 64 << 20)   # a busy CPU must not make the capture drop
    sock.bind((dev, 0))
    sock.settimeout(0.2)
    print(f"link_wire: capturing on {dev}", flush=True)
    while not stop.is_set():
        try:
            data, anc, _, addr = sock.recvmsg(65536, socket.CMSG_SPACE(16))
        except socket.timeout:
            continue
        except InterruptedError:
            continue
        t_ns = 0
        for level, kind, value in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= 16:
                sec, nsec = struct.unpack("qq", value[:16])
                t_ns = sec * 1_000_000_000 + nsec
        cap.add(data, addr[2] == PACKET_OUTGOING, t_ns)
    _, cap.dropped = struct.unpack("II", sock.getsockopt(SOL_PACKET, PACKET_STATISTICS, 8))
    sock.close()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 4 or argv[2] != "--domain" or not argv[3].isdigit():
        print("usage: python -m emiff_cli.link_wire DEV OUT.json --domain ROS_DOMAIN_ID", file=sys.stderr)
        return 2
    dev, out, domain = argv[0], argv[1], int(argv[3])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cap = Capture(domain)
    try:
        capture(dev, cap, stop)
    except OSError as e:
        print(f"link_wire: capture on {dev} failed: {e}", file=sys.stderr)
        return 1
    tmp = out + ".partial"
    with open(tmp, "w") as f:
        json.dump(cap.report(), f)
    os.replace(tmp, out)
    print(f"link_wire: wrote {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
