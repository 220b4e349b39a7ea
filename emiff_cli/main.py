"""`emiff SUBCOMMAND ...`: a table of subcommands, each a module with `main(argv) -> int`.

Modules are imported only when their subcommand runs, so `emiff --help` stays instant and a
subcommand that needs torch or rclpy does not slow the others down.
"""
from __future__ import annotations

import importlib
import sys

# name -> (module with main(argv), one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "sample": ("emiff_cli.sample_cmd", "write a synthetic DAIR-V2X-C-format folder"),
    "convert": ("emiff_cli.convert_cmd", "DAIR-V2X-C folder -> MCAP of the replay topics"),
    "replay": ("emiff_cli.replay_cmd", "publish an MCAP's topics with the recorded timing"),
    "record": ("emiff_cli.record_cmd", "record topics to an MCAP"),
    "recover": ("emiff_cli.recover_cmd", "the messages of an unfinished MCAP (killed recorder) as a finalised one"),
    "topic": ("emiff_cli.topic_cmd", "topic list|hz|bw|echo (the ros2 command is not on PyPI)"),
    "model": ("emiff_cli.model_cmd", "print a preset's shapes, parameters, MACs and transmitted bytes"),
    "checkpoint": ("emiff_cli.checkpoint_cmd", "export a training checkpoint for shipping, or show one"),
    "train": ("emiff_cli.train", "train a preset/variant on a DAIR-V2X-C folder"),
    "eval": ("emiff_cli.eval_cmd", "score a checkpoint, result JSONs or a recording with the DAIR-V2X protocol"),
    "keygen": ("emiff_cli.keygen", "an Ed25519 key pair for signed feature frames"),
    "link": ("emiff_cli.link", "infrastructure and vehicle on two hosts (network namespaces) over a rate-limited link"),
    "demo": ("emiff_cli.demo", "the one-command demo: sample, convert, both nodes, replay, summary"),
}


def _usage() -> str:
    lines = ["usage: emiff SUBCOMMAND [options]   (emiff SUBCOMMAND --help for its options)", "", "subcommands:"]
    lines += [f"  {name:<10} {text}" for name, (_, text) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"emiff: unknown subcommand {name!r}; expected one of {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
