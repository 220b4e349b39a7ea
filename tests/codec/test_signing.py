"""msg_codec/signing.py: Ed25519 trailer, key ids, and the replay window (the node test covers the wire)."""
from __future__ import annotations

import numpy as np
import pytest

from msg_codec.feature_frame import FeatureFrame, encode_frame
from msg_codec.signing import (TRAILER_SIZE, BadSignature, KeyFileError, Replayed, Signer, UnknownKey, Unsigned,
                               Verifier, generate_keypair, load_public_keys)

FMT = "emiff/v1;fp32"


def frame(stamp_ns: int) -> bytes:
    return encode_frame(FeatureFrame(np.ones((1, 2, 3, 4), np.float32), np.eye(3), (64, 48), (1.0, 1.0), (64, 64),
                                     np.eye(4), stamp_ns, 0))


@pytest.fixture
def keys(tmp_path):
    a, b = generate_keypair(tmp_path / "a"), generate_keypair(tmp_path / "b")
    return Signer(a[0]), Signer(b[0]), Verifier(load_public_keys([a[1]]), window_ns=1_000_000_000)


def test_good_frame_verifies_and_is_admitted_once(keys):
    sa, _, v = keys
    data, fmt = sa.sign(frame(5), FMT)
    assert fmt == FMT + ";ed25519" and len(data) == len(frame(5)) + TRAILER_SIZE
    got, kid = v.verify(data, fmt)
    assert got == frame(5) and kid == sa.key_id
    v.admit(kid, 5)
    with pytest.raises(Replayed, match="already accepted"):
        v.admit(kid, 5)


@pytest.mark.parametrize("where", [0, 100, -TRAILER_SIZE + 3])
def test_any_changed_byte_fails(keys, where):
    sa, _, v = keys
    data, fmt = sa.sign(frame(5), FMT)
    b = bytearray(data)
    b[where] ^= 1
    with pytest.raises(BadSignature):
        v.verify(bytes(b), fmt)


def test_changed_format_fails(keys):
    sa, _, v = keys
    data, _ = sa.sign(frame(5), FMT)
    with pytest.raises(BadSignature):
        v.verify(data, "emiff/v1;fp16;ed25519")


def test_wrong_key_unsigned_and_short(keys):
    sa, sb, v = keys
    with pytest.raises(UnknownKey):
        v.verify(*sb.sign(frame(5), FMT))
    with pytest.raises(Unsigned):
        v.verify(frame(5), FMT)
    with pytest.raises(BadSignature, match="trailer"):
        v.verify(b"short", FMT + ";ed25519")


def test_replay_window(keys):
    sa, _, v = keys
    kid = sa.key_id
    v.admit(kid, 10_000_000_000)
    v.admit(kid, 9_500_000_000)                  # late but inside the 1 s window: accepted
    with pytest.raises(Replayed, match="behind the newest"):
        v.admit(kid, 8_900_000_000)


def test_key_files(tmp_path):
    with pytest.raises(KeyFileError, match="no such file"):
        Signer(tmp_path / "none.key")
    (tmp_path / "x.key").write_text("garbage")
    with pytest.raises(KeyFileError, match="x.key"):
        Signer(tmp_path / "x.key")
    k, p = generate_keypair(tmp_path / "k")
    assert oct(k.stat().st_mode & 0o777) == "0o600"
    with pytest.raises(KeyFileError, match="already exists"):
        generate_keypair(tmp_path / "k")
    with pytest.raises(KeyFileError, match="not a PEM public key"):
        load_public_keys([k])                    # a private key is not a public key file
