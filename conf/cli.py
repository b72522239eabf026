"""The command line every flow shares: `profile=NAME data_root=DIR section.key=value ... | --help`."""
from __future__ import annotations

import sys
from typing import Callable

from conf.config import Config, ConfigError, config_from_argv, help_text


def parse_cli(argv: list[str] | None, doc: str, check: Callable[[Config], None] | None = None) -> Config:
    """The checked config, or exit: 0 after --help, 2 with a message naming the bad key. `check(cfg)`
    looks at the flow's own inputs (a file a key names) and raises ConfigError, still before any work."""
    argv = sys.argv[1:] if argv is None else argv
    help_if_asked(argv, doc)
    try:
        cfg = config_from_argv(argv)
        if check is not None:
            check(cfg)
        return cfg
    except ConfigError as e:
        _exit(e)


def answer_early(name: str, doc: str) -> None:
    """In a flow run as a script (name is "__main__"), before it imports its tasks: answer --help, or a
    command line that is no config, now. Ray, MLflow and torch take seconds to import (the CNN flows
    about 8 s), which --help and a mistyped key should not wait for. main() reads the same line again
    (a pure function of it, milliseconds), with the flow's own checks. Imported as a module (tests), a
    flow skips this and main(argv) does it all."""
    if name != "__main__":
        return
    argv = sys.argv[1:]
    help_if_asked(argv, doc)
    try:
        config_from_argv(argv)
    except ConfigError as e:
        _exit(e)


def help_if_asked(argv: list[str], doc: str) -> None:
    """With -h, --help or help among the arguments: print the flow's usage and every key with the
    default of the profile given (profile=...), and exit 0."""
    if any(a in ("-h", "--help", "help") for a in argv):
        profile = next((a.split("=", 1)[1] for a in argv if a.startswith("profile=")), "laptop")
        try:
            text = help_text(profile)  # a profile that does not exist is an error, not the laptop's defaults
        except ConfigError as e:
            _exit(e)
        print((doc or "").strip() + "\n\n" + text)
        raise SystemExit(0)


def checked(check: Callable, *args):
    """check(*args), or exit 2 as parse_cli does: for a check that needs more than the config, e.g. the
    resources of the Ray cluster just joined, still before any stage."""
    try:
        return check(*args)
    except ConfigError as e:
        _exit(e)


def run_script(main: Callable, *args):
    """A flow's command line: main(*args), where Ctrl-C ends it as SIGTERM does, with one line and no
    traceback (Ray's, from inside ray.wait, told a user nothing), exit 130. Its MLflow run ends KILLED
    (tasks.tracking.FlowRun), and every stage, cell and training is written whole, so a rerun goes on."""
    try:
        return main(*args)
    except KeyboardInterrupt:
        # Ray's core worker logs the tasks it drops as it shuts down ("Failed to push error to driver"):
        # shut it down first, so that this line is the last (one interrupt in ~80 had such a line after it)
        ray = sys.modules.get("ray")  # a flow that never imported Ray does not load it now
        if ray is not None and ray.is_initialized():
            ray.shutdown()
        print("interrupted (Ctrl-C): what had finished is stored; the same command goes on from there",
              file=sys.stderr)
        raise SystemExit(130) from None


def _exit(e: ConfigError):
    print(f"error: {e}\n(run with --help for every key, its default and meaning)", file=sys.stderr)
    raise SystemExit(2) from None
