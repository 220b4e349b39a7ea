"""`emiff keygen PREFIX`: an Ed25519 key pair for signed feature frames (msg_codec/signing.py).

Writes PREFIX.key (private, mode 0600: give it to the infrastructure node, `-p sign_key:=PREFIX.key`) and
PREFIX.pub (public: give it to the vehicle node, `-p trusted_keys:=PREFIX.pub[,OTHER.pub]`). Never overwrites.
"""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="emiff keygen", description=__doc__.split("\n")[0])
    p.add_argument("prefix", help="writes PREFIX.key and PREFIX.pub")
    a = p.parse_args(argv)
    from msg_codec.signing import KeyFileError, generate_keypair
    try:
        key, pub = generate_keypair(a.prefix)
    except (KeyFileError, OSError) as e:
        print(f"emiff keygen: {e}", file=sys.stderr)
        return 2
    print(f"private key {key} (infrastructure node: -p sign_key:={key})")
    print(f"public key  {pub} (vehicle node: -p trusted_keys:={pub})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
