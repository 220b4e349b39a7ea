"""The exception tree of msg_codec: one root, one class per way a wire input can be wrong.

Every message is one line that carries the offending values and what was expected, e.g.
`TruncatedFrame("frame is 33 000 B, header declares 33 204 B")` (docs/architecture.md#errors, modelled on foxglove/mcap's
`UnsupportedCompressionError`). All derive from `CodecError`, itself a `ValueError`, so a node can drop a bad
message with one `except CodecError` and count it.

Feature frame decoding raises, in the order the checks run (docs/architecture.md#the-feature-frame):
  FrameTooShort -> BadMagic -> UnsupportedVersion -> BadHeaderField -> ShapeError / LimitExceeded
  -> LengthMismatch (TruncatedFrame, TrailingBytes) -> ChecksumMismatch -> DecompressionError
  -> InvalidValue (NonFiniteValue).
"""
from __future__ import annotations


class CodecError(ValueError):
    """Root of every msg_codec error."""


# ---- feature frame: decoding --------------------------------------------------------------------------------------
class FrameTooShort(CodecError):
    """Fewer bytes than the fixed header."""


class BadMagic(CodecError):
    """The first four bytes are not the frame magic."""


class UnsupportedVersion(CodecError):
    """A version this decoder does not know (future versions are refused, not guessed)."""


class BadHeaderField(CodecError):
    """A header code out of range: dtype, quantization mode, flags, reserved bytes, scale count."""


class ShapeError(CodecError):
    """A declared shape the frame cannot hold: ndim, a zero or too-large dimension, batch != 1."""


class LimitExceeded(CodecError):
    """Declared element count or byte size above the configured `Limits` (checked before allocating)."""


class LengthMismatch(CodecError):
    """Declared lengths disagree with each other or with the bytes present."""


class TruncatedFrame(LengthMismatch):
    """Fewer bytes present than the header declares."""


class TrailingBytes(LengthMismatch):
    """More bytes present than the header declares."""


class ChecksumMismatch(CodecError):
    """CRC32 over the frame does not match the stored one."""


class DecompressionError(CodecError):
    """The zstd payload is corrupt or does not inflate to exactly the declared size (zstd bomb)."""


class InvalidValue(CodecError):
    """A decoded or supplied value outside its domain (negative scale, bad count, ...)."""


class NonFiniteValue(InvalidValue):
    """NaN or Inf in the tensor, the scales, K, T or the resize scale."""


# ---- feature frame: encoding / formats -----------------------------------------------------------------------------
class InvalidFrame(CodecError):
    """A `FeatureFrame` that cannot be encoded (wrong shape or dtype, values fp16 cannot hold, ...)."""


class FormatMismatch(CodecError):
    """A CompressedImage whose `format` is not an emiff frame, or an unknown format string."""


# ---- ROS message conversions -----------------------------------------------------------------------------------------
class MarkerError(CodecError):
    """A MarkerArray that is not in the detections encoding (docs/architecture.md#topics-frames-and-stamps); names the marker index."""


class MessageFieldError(CodecError):
    """A CameraInfo / PoseStamped / stamp field with a bad value or size."""


class SchemaError(CodecError):
    """A message type whose .msg definition cannot be found or parsed."""
