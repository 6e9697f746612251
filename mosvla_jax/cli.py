"""Shared command-line plumbing: quiet logs, and user errors printed as one line instead of a traceback."""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mosvla_jax.errors import InvalidInputError, MosVlaError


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
    except (AttributeError, KeyError, ValueError, TypeError, flags.Error) as error:
        # absl names the first --config.* override it saw, not the unknown one: find it in the config itself
        unknown = _first_unknown_override(argv)
        if unknown is None and isinstance(error, AttributeError | KeyError):
            key = next((a.split("=")[0].lstrip("-") for a in argv[1:] if a.startswith("--config.")), "?")
            unknown = key, next(iter(re.findall(r'Did you mean "([^"]+)"', str(error))), None)
        if unknown is not None:
            key, hint = unknown
            _fail(
                f"unknown config key {key!r}"
                + (f" (did you mean {hint!r}?)" if hint else "")
                + "; the fields and their meaning are listed in the config file"
            )
        _fail(f"bad flag or config: {str(error).splitlines()[-1].strip()}")
    return []


def _first_unknown_override(argv: list[str]) -> tuple[str, str | None] | None:
    """The first `--config.a.b=...` override of argv that the config file has no field for, as ("config.a.b",
    the closest existing key or None); None when every override exists or the config cannot be loaded."""
    import difflib
    import importlib.util

    from ml_collections import ConfigDict

    spec_text = None
    for i, arg in enumerate(argv[1:], start=1):
        if arg.startswith("--config="):
            spec_text = arg.split("=", 1)[1]
        elif arg == "--config" and i + 1 < len(argv):
            spec_text = argv[i + 1]
    if not spec_text:
        return None
    path, _, config_arg = spec_text.partition(":")
    try:
        spec = importlib.util.spec_from_file_location("_mosvla_cli_config", path)
        module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        spec.loader.exec_module(module)  # type: ignore[union-attr]
        config = module.get_config(config_arg) if config_arg else module.get_config()
    except Exception:
        return None
    for arg in argv[1:]:
        if not arg.startswith("--config."):
            continue
        parts = arg[2:].split("=")[0].split(".")[1:]
        node = config
        for depth, part in enumerate(parts):
            if isinstance(node, ConfigDict) and part in node:
                node = node[part]
                continue
            close = difflib.get_close_matches(part, list(node.keys()) if isinstance(node, ConfigDict) else [], n=1)
            return "config." + ".".join(parts), ".".join(parts[:depth] + close) if close else None
    return None


def _fail_on_unloaded_config(parsed: object) -> None:
    """ml_collections defers a config file's load error (a missing file) to the first access; report it now."""
    for name in parsed:  # type: ignore[attr-defined]
        value = parsed[name].value  # type: ignore[index]
        if type(value).__name__ == "_ErrorConfig":  # the placeholder config_flags leaves when loading failed
            error = str(vars(value).get("_error", "")).strip().splitlines() or ["unreadable"]
            _fail(
                f"cannot load the config file of --{name} ({error[-1].strip()}); pass an existing file such as "
                "configs/tiny.py (or configs/tiny.py:baseline)"
            )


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


def output_folder(path: str | Path, flag: str) -> Path:
    """The folder `path` given by `--<flag>`, created (with its parents) and checked writable before any long
    work. Raises InvalidInputError (one line) when it is a file, or cannot be created or written."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise InvalidInputError(f"--{flag}={str(folder)!r} is a file, not a folder; pass a folder for the results")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InvalidInputError(
            f"--{flag}={str(folder)!r} cannot be created ({error.strerror or error}); choose a writable folder"
        ) from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InvalidInputError(f"--{flag}={str(folder)!r} is not writable; choose a writable folder")
    return folder
