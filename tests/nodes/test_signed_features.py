"""Signed feature frames over ROS: the infrastructure node signs (`-p sign_key:=`), the vehicle node accepts only
frames of its trusted keys within the replay window. A tampered, wrongly keyed, replayed or unsigned frame
costs one line naming why, and that vehicle frame runs vehicle-only; a good one is fused again afterwards."""
from __future__ import annotations

import re
import struct
import subprocess
import zlib
import sys
from pathlib import Path

import pytest

from msg_codec.feature_frame import frame_to_msg
from msg_codec.signing import TRAILER_SIZE, Signer
from tests.nodes.harness import (DETECTIONS, DIAGNOSTICS, FEATURE, INFRA_INPUTS, VEHICLE_INPUTS, Bus, start_node,
                                 stop, vehicle_diag, wait_ready)
from tests.nodes.test_bad_features import real_frame

pytestmark = pytest.mark.ros
EMIFF = str(Path(sys.executable).with_name("emiff"))
FMT = "emiff/v1;fp32"


def keygen(prefix: Path) -> tuple[Path, Path]:
    r = subprocess.run([EMIFF, "keygen", str(prefix)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return Path(f"{prefix}.key"), Path(f"{prefix}.pub")


def test_signed_features_end_to_end(ros_domain, tiny_set, tmp_path):
    key, pub = keygen(tmp_path / "infra")
    other_key, _ = keygen(tmp_path / "other")
    again = subprocess.run([EMIFF, "keygen", str(tmp_path / "infra")], capture_output=True, text=True)
    assert again.returncode == 2 and "already exists" in again.stderr      # keys are never overwritten
    ilog, vlog = tmp_path / "infra.log", tmp_path / "vehicle.log"
    ck = str(tiny_set.checkpoint)
    bus = Bus(ros_domain, tiny_set.mcap)
    # every other pair, and max_age between a pair's own feature age and the previous used pair's: no frame
    # can fuse a neighbour's feature (DAIR infrastructure stamps are tens of ms off the vehicle's)
    ks = [0, 2, 4, 5, 7, 9]
    v_st = {k: next(m.log_time_ns for m in bus.pairs[k] if m.topic == VEHICLE_INPUTS[0]) for k in ks}
    i_st = {k: bus.infra_stamp(k) for k in ks}
    own = max(abs(v_st[k] - i_st[k]) for k in ks)
    neighbour = min(v_st[b] - i_st[a] for a, b in zip(ks, ks[1:]))
    assert own < neighbour, (own, neighbour)
    max_age_ms = (own + neighbour) / 2e6
    good, bad = Signer(key), Signer(other_key)

    def signed(k: int, signer: Signer = good):
        data, fmt = signer.sign(real_frame(tiny_set, k), FMT)
        return frame_to_msg(data, bus.infra_stamp(k), fmt=fmt)

    tampered = signed(ks[1])
    body = bytearray(tampered.data)
    body[400] ^= 0x01                      # one tensor byte (frame CRC fixed below): only the signature can tell
    frame = bytes(body[:-TRAILER_SIZE])
    frame = frame[:-4] + struct.pack("<I", zlib.crc32(frame[:-4]))
    tampered.data = frame + bytes(body[-TRAILER_SIZE:])
    unsigned = frame_to_msg(real_frame(tiny_set, ks[4]), bus.infra_stamp(ks[4]), fmt=FMT)
    infra = start_node("infra", ros_domain, ilog, {"checkpoint": ck, "sign_key": str(key)})
    vehicle = start_node("vehicle", ros_domain, vlog, {"checkpoint": ck, "trusted_keys": str(pub), "wait_ms": 1500.0,
                                                       "max_age_ms": max_age_ms})
    try:
        wait_ready(infra, ilog)
        wait_ready(vehicle, vlog)
        bus.wait_matched(INFRA_INPUTS + VEHICLE_INPUTS + [FEATURE])
        bus.wait_writers([FEATURE, DETECTIONS, DIAGNOSTICS])
        bus.publish_pair(0, sides=("infrastructure",))                 # the infrastructure node signs this one
        first = bus.wait_count(FEATURE, 1, timeout_s=180)[0].msg
        bus.publish_pair(0, sides=("vehicle",))
        bus.wait_count(DETECTIONS, 1, timeout_s=180)
        cases = [(ks[1], tampered, "BadSignature"), (ks[2], signed(ks[2], bad), "UnknownKey"),
                 (ks[3], first, "Replayed"), (ks[4], unsigned, "Unsigned"), (ks[5], signed(ks[5]), None)]
        for n, (k, msg, _) in enumerate(cases):
            bus.feature_pub.publish(msg)
            bus.publish_pair(k, sides=("vehicle",))
            bus.wait_count(DETECTIONS, n + 2, timeout_s=180)
        diags = bus.wait_count(DIAGNOSTICS, 6, timeout_s=60, name="emiff_vehicle_node")
        infra_diag = [r for r in bus.got[DIAGNOSTICS] if any(s.name == "emiff_infra_node" for s in r.msg.status)]
        assert infra.poll() is None and vehicle.poll() is None
    finally:
        rc_v, rc_i = stop(vehicle), stop(infra)
        bus.close()
    assert rc_v == 0 and rc_i == 0
    assert first.format == FMT + ";ed25519"
    fused = [vehicle_diag(d)["fused"] for d in diags[:6]]
    assert fused == ["1", "0", "0", "0", "0", "1"], fused
    from msg_codec.diagnostics import diagnostic_values
    idiag = diagnostic_values(infra_diag[0].msg, "emiff_infra_node")
    assert int(idiag["signature_bytes"]) == TRAILER_SIZE == 76
    assert int(idiag["frame_bytes"]) == len(first.data)                 # the figures count the signature
    assert int(vehicle_diag(diags[0])["feature_frame_bytes"]) == len(first.data)
    assert int(vehicle_diag(diags[5])["bad_features"]) == 4
    lines = [l for l in vlog.read_text().splitlines() if "bad feature message" in l]
    assert len(lines) == 4, "\n".join(lines)
    for (_, _, error), line in zip(cases, lines):
        assert re.search(rf"\b{error}\b", line), (error, line)
    assert "Traceback" not in vlog.read_text() + ilog.read_text()


def test_a_bad_key_file_is_one_line_and_exit_2(ros_domain, tiny_set, tmp_path):
    bad = tmp_path / "bad.pub"
    bad.write_text("not a key")
    log = tmp_path / "vehicle.log"
    p = start_node("vehicle", ros_domain, log, {"checkpoint": str(tiny_set.checkpoint), "trusted_keys": str(bad)})
    assert p.wait(timeout=120) == 2
    text = log.read_text()
    assert "parameter trusted_keys" in text and str(bad) in text and "Traceback" not in text, text
