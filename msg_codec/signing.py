"""Signed feature frames (optional, off by default): Ed25519 with the `cryptography` package.

The infrastructure node appends a 76-byte trailer to the frame bytes and marks the CompressedImage format
with ";ed25519" (e.g. "emiff/v1;fp32;ed25519"):

    offset  size  field
         0     N  the feature frame (msg_codec/feature_frame.py), unchanged
         N    64  Ed25519 signature over DOMAIN + format (without the suffix) + b"\\0" + frame bytes
      N+64     8  key id: the first 8 bytes of SHA-256 of the raw 32-byte public key
      N+72     4  b"ESG1"

The vehicle node checks, in this order: the format says signed, the trailer is there, the key id is one of
the configured public keys, the signature verifies, and (after decoding) the frame is fresh: its stamp is
not older than `window_ns` behind the newest stamp accepted from that key and has not been accepted before.
Each failure is a CodecError subclass, so it costs that feature (one line) and the vehicle frame runs
vehicle-only. Keys: `emiff keygen PREFIX` writes PREFIX.key (private, mode 0600) and PREFIX.pub.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from msg_codec.errors import CodecError

SUFFIX = ";ed25519"
MAGIC = b"ESG1"
SIG_SIZE, KEY_ID_SIZE = 64, 8
TRAILER_SIZE = SIG_SIZE + KEY_ID_SIZE + len(MAGIC)     # 76 bytes per message
DOMAIN = b"emiff feature frame v1\0"


class SignatureError(CodecError):
    """A feature whose signature is missing, unknown, wrong, or that was already seen."""


class Unsigned(SignatureError):
    """Signed frames are required and this one carries no signature."""


class UnknownKey(SignatureError):
    """Signed by a key that is not among the configured public keys."""


class BadSignature(SignatureError):
    """The signature does not verify: the frame or its format was changed, or it is not a signature."""


class Replayed(SignatureError):
    """A correctly signed frame already accepted, or older than the replay window."""


class KeyFileError(ValueError):
    """A key file that cannot be read or is not an Ed25519 key; names the file."""


def _raw_public(pub) -> bytes:
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat
    return pub.public_bytes(Encoding.Raw, PublicFormat.Raw)


def key_id(pub) -> bytes:
    return hashlib.sha256(_raw_public(pub)).digest()[:KEY_ID_SIZE]


def _message(fmt: str, frame: bytes) -> bytes:
    return DOMAIN + fmt.encode("utf-8") + b"\0" + frame


def generate_keypair(prefix: str | os.PathLike) -> tuple[Path, Path]:
    """Write PREFIX.key (PKCS8 PEM, mode 0600, never overwritten) and PREFIX.pub (SubjectPublicKeyInfo PEM)."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat, PublicFormat
    key_path, pub_path = Path(f"{prefix}.key"), Path(f"{prefix}.pub")
    for p in (key_path, pub_path):
        if p.exists():
            raise KeyFileError(f"{p}: already exists; choose another prefix (keys are never overwritten)")
    key = Ed25519PrivateKey.generate()
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption()))
    pub_path.write_bytes(key.public_key().public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo))
    return key_path, pub_path


def _read_pem(path: str | os.PathLike, what: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise KeyFileError(f"{what} {p}: no such file (make one with `emiff keygen PREFIX`)")
    data = p.read_bytes()
    if len(data) > 16384:
        raise KeyFileError(f"{what} {p}: {len(data)} B, expected a PEM key of a few hundred bytes")
    return data


class Signer:
    """Signs frames with one private key file."""

    def __init__(self, key_file: str | os.PathLike):
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        from cryptography.hazmat.primitives.serialization import load_pem_private_key
        try:
            key = load_pem_private_key(_read_pem(key_file, "private key"), password=None)
        except (ValueError, TypeError) as e:
            raise KeyFileError(f"private key {key_file}: not an unencrypted PEM private key ({e})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFileError(f"private key {key_file}: {type(key).__name__}, expected an Ed25519 key")
        self._key, self.key_id = key, key_id(key.public_key())

    def sign(self, frame: bytes, fmt: str) -> tuple[bytes, str]:
        """(frame bytes, format) -> (frame + trailer, format + ';ed25519')."""
        sig = self._key.sign(_message(fmt, frame))
        return bytes(frame) + sig + self.key_id + MAGIC, fmt + SUFFIX


def load_public_keys(files) -> dict[bytes, object]:
    """Public key files (PEM) -> {key id: Ed25519PublicKey}."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    from cryptography.hazmat.primitives.serialization import load_pem_public_key
    keys = {}
    for f in files:
        try:
            pub = load_pem_public_key(_read_pem(f, "public key"))
        except (ValueError, TypeError) as e:
            raise KeyFileError(f"public key {f}: not a PEM public key ({e})") from None
        if not isinstance(pub, Ed25519PublicKey):
            raise KeyFileError(f"public key {f}: {type(pub).__name__}, expected an Ed25519 key")
        keys[key_id(pub)] = pub
    if not keys:
        raise KeyFileError("trusted keys: no public key file given")
    return keys


@dataclass
class Verifier:
    """Accepts frames signed by `keys` within a replay window of `window_ns` per key."""
    keys: dict[bytes, object]
    window_ns: int = 2_000_000_000
    _newest: dict[bytes, int] = field(default_factory=dict)
    _seen: dict[bytes, set] = field(default_factory=dict)

    def verify(self, data: bytes, fmt: str) -> tuple[bytes, bytes]:
        """(message data, format) -> (frame bytes, key id). Raises Unsigned, UnknownKey or BadSignature."""
        from cryptography.exceptions import InvalidSignature
        if not fmt.endswith(SUFFIX):
            raise Unsigned(f"format {fmt!r} has no {SUFFIX!r}: this node accepts only signed features")
        if len(data) < TRAILER_SIZE or data[-len(MAGIC):] != MAGIC:
            raise BadSignature(f"{len(data)} B: expected a {TRAILER_SIZE}-byte signature trailer ending {MAGIC!r}")
        frame, sig = data[:-TRAILER_SIZE], data[-TRAILER_SIZE:-TRAILER_SIZE + SIG_SIZE]
        kid = data[-KEY_ID_SIZE - len(MAGIC):-len(MAGIC)]
        pub = self.keys.get(kid)
        if pub is None:
            raise UnknownKey(f"signed by key id {kid.hex()}, expected one of {sorted(k.hex() for k in self.keys)}")
        try:
            pub.verify(sig, _message(fmt[:-len(SUFFIX)], frame))
        except InvalidSignature:
            raise BadSignature(f"signature of key id {kid.hex()} does not verify (frame or format altered)") from None
        return frame, kid

    def admit(self, kid: bytes, stamp_ns: int) -> None:
        """A verified frame's stamp: Replayed if seen before or older than the window behind the newest."""
        newest = self._newest.get(kid)
        seen = self._seen.setdefault(kid, set())
        if newest is not None and stamp_ns <= newest - self.window_ns:
            raise Replayed(f"stamp {stamp_ns} is {(newest - stamp_ns) / 1e6:.0f} ms behind the newest accepted "
                           f"{newest} of key id {kid.hex()}; replay window {self.window_ns / 1e6:.0f} ms")
        if stamp_ns in seen:
            raise Replayed(f"stamp {stamp_ns} of key id {kid.hex()} was already accepted (a replayed frame)")
        seen.add(stamp_ns)
        if newest is None or stamp_ns > newest:
            self._newest[kid] = newest = stamp_ns
        self._seen[kid] = {s for s in seen if s > newest - self.window_ns}
