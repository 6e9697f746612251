"""Shared command-line plumbing: quiet logs, and user errors printed as one line instead of a traceback."""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable
from typing import Any

from mosvla_jax.errors import MosVlaError


def quiet_logs() -> None:
    """Silence TensorFlow/XLA start-up chatter and absl INFO lines."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    logging.get_absl_logger().addFilter(_drop_orbax_tracebacks)


def _drop_orbax_tracebacks(record: Any) -> bool:
    """orbax logs a failed background save with its traceback; train() re-raises it as one clear line."""
    return not (record.exc_info and "orbax" in str(record.pathname))


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_flags(argv: list[str]) -> list[str]:
    """absl flag parser that turns a bad `--config.*` override or config file into one clear line.

    Pass as `app.run(main, flags_parser=parse_flags)`. Flag names may be spelt with hyphens (`--one-shot`).
    """
    from absl import flags

    argv = [argv[0]] + [_underscore_flag_name(a) for a in argv[1:]]
    try:
        remaining = flags.FLAGS(argv)
        _fail_on_unloaded_config(flags.FLAGS)
        return remaining
    except (AttributeError, KeyError) as error:
        key = next((a.split("=")[0].lstrip("-") for a in argv[1:] if a.startswith("--config.")), "?")
        hint = re.findall(r'Did you mean "([^"]+)"', str(error))
        _fail(f"unknown config key {key!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
              + "; the fields and their meaning are listed in the config file")
    except (ValueError, TypeError, flags.Error) as error:
        _fail(f"bad flag or config: {str(error).splitlines()[-1].strip()}")
    return []


def _fail_on_unloaded_config(parsed: object) -> None:
    """ml_collections defers a config file's load error (a missing file) to the first access; report it now."""
    for name in parsed:  # type: ignore[attr-defined]
        value = parsed[name].value  # type: ignore[index]
        if type(value).__name__ == "_ErrorConfig":  # the placeholder config_flags leaves when loading failed
            error = str(vars(value).get("_error", "")).strip().splitlines() or ["unreadable"]
            _fail(f"cannot load the config file of --{name} ({error[-1].strip()}); pass an existing file such as "
                  "configs/tiny.py (or configs/tiny.py:baseline)")


def _underscore_flag_name(arg: str) -> str:
    if not arg.startswith("--") or arg.startswith("--config"):
        return arg
    name, sep, value = arg[2:].partition("=")
    return "--" + name.replace("-", "_") + sep + value


def run_main(main: Callable[[list[str]], None]) -> Callable[[list[str]], None]:
    """Wrap an absl main so that a MosVlaError prints `error: <message>` and exits with status 2."""

    def wrapped(argv: list[str]) -> None:
        quiet_logs()
        try:
            main(argv)
        except MosVlaError as error:
            _fail(str(error))

    return wrapped
