"""The command line every flow shares: `profile=NAME data_root=DIR section.key=value ... | --help`."""
from __future__ import annotations

import sys

from conf.config import Config, ConfigError, config_from_argv, help_text


def parse_cli(argv: list[str] | None, doc: str) -> Config:
    """The checked config, or exit: 0 after --help, 2 with a message naming the bad key."""
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help", "help") for a in argv):
        profile = next((a.split("=", 1)[1] for a in argv if a.startswith("profile=")), "laptop")
        print((doc or "").strip() + "\n\n" + help_text(profile if profile in ("laptop", "paper") else "laptop"))
        raise SystemExit(0)
    try:
        return config_from_argv(argv)
    except ConfigError as e:
        print(f"error: {e}\n(run with --help for every key, its default and meaning)", file=sys.stderr)
        raise SystemExit(2) from None
