"""A user's mistake on the command line ends in one line, never a traceback.

Every palm-* CLI answers a bad flag, a missing file or an unreachable server with

    palm-X: --flag: what was wrong and what to do

on stderr and exit status 2. The pieces, shared by every CLI (torch-free):

- `ArgumentParser`: argparse with its error (bad type, bad choice, missing or unknown flag) on
  one line in that form instead of the usage block;
- `UsageError(flag, message)`: raised by a CLI's own checks; `run_cli` prints it;
- `from_validation_error`: a pydantic ValidationError (config models behind flags) as a UsageError
  naming the flag, not the field, and without the documentation link;
- `run_cli(prog, main, argv)`: the wrapper every console script's `main` goes through.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

from palm_client import errors
from palm_client.workers import WorkerStartError

USAGE_EXIT = 2  # the exit status of a usage error (argparse's)


class UsageError(Exception):
    """`flag` (e.g. "--ckpt", or None for the command as a whole): `message`."""

    def __init__(self, flag: str | None, message: str):
        super().__init__(f"{flag}: {message}" if flag else message)
        self.flag = flag
        self.message = message

    def __reduce__(self):  # crosses process pools (palm-eval's workers) intact
        return (type(self), (self.flag, self.message))


def flag_of(field: str) -> str:
    """The command-line flag of a config field: max_batch -> --max-batch."""
    return "--" + field.replace("_", "-")


def _value(v: Any, limit: int = 80) -> str:
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def from_validation_error(
    exc: Any, name_of: Callable[[str], str] | None = None, file: str | None = None, hint: str = ""
) -> UsageError:
    """The first error of a pydantic ValidationError as one line naming the flag of its field.

    `name_of` turns a field path ("max_batch", "model.backbone.width") into what the user typed
    (default: `flag_of`); with `file` the field is named as a key of that config file instead.
    `hint` (what to do) ends the line."""
    errs = exc.errors() if hasattr(exc, "errors") else []
    if not errs:
        return UsageError(None, str(exc).splitlines()[0])
    e = errs[0]
    path = ".".join(str(p) for p in e.get("loc", ()))
    msg = str(e.get("msg", "invalid value"))
    msg = msg.removeprefix("Value error, ")
    if e.get("type") == "missing":
        msg = "required, not given"
    elif "input" in e and e.get("type") != "value_error":
        msg = f"{msg[:1].lower()}{msg[1:]}, got {_value(e['input'])}"
    more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
    if not path:  # a model-level check: its message names the field itself
        return UsageError(None, (msg if file else flag_first(msg)) + more + hint)
    name = f"{file}: {path}" if file else (name_of or flag_of)(path)
    return UsageError(name, msg + more + hint)


def flag_first(message: str, fields: Any = None) -> str:
    """ "ckpt: /x is not a checkpoint" -> "--ckpt: /x is not a checkpoint" (messages of config
    validators and loaders name the field, a CLI user knows the flag); `fields` limits the names
    (default: any lower-case identifier)."""
    name, sep, rest = message.partition(": ")
    ok = name in fields if fields is not None else (name.isidentifier() and name.islower())
    return f"{flag_of(name)}: {rest}" if sep and ok else message


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are one line: `prog: --flag: message`, exit 2."""

    def error(self, message: str) -> NoReturn:
        flag = None
        if message.startswith("argument "):
            flag, _, message = message[len("argument ") :].partition(": ")
            flag = flag.split("/")[-1]
        elif message.startswith("unrecognized arguments: "):
            flag, message = message.split(": ", 1)[1].split()[0], f"unknown option (see {self.prog} --help)"
        elif message.startswith("the following arguments are required: "):
            flag, message = message.split(": ", 1)[1], "required, not given"
        self.exit(USAGE_EXIT, f"{self.prog}: {UsageError(flag, message)}\n")


def at_least(low: float, kind: type = int) -> Callable[[str], Any]:
    """An argparse type: a number of `kind` >= `low`, with the bound in its error."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if kind is int else 'a number'} >= {low}, got {text!r}"
            ) from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected >= {low}, got {text}")
        return value

    return parse


def lower_choice(choices: tuple[str, ...]) -> Callable[[str], str]:
    """An argparse type: one of `choices`, in any letter case (RAW and raw are the same)."""

    def parse(text: str) -> str:
        if text.lower() not in choices:
            raise argparse.ArgumentTypeError(f"expected one of {', '.join(choices)}, got {text!r}")
        return text.lower()

    return parse


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside, SIGTERM raises KeyboardInterrupt in the main thread, as Ctrl-C does: a command that
    started children (a palm-serve, a worker pool) stops them in its `finally` blocks instead of
    dying with them still running. Outside the main thread it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_cli(prog: str, main: Callable[[list[str] | None], Any], argv: list[str] | None = None) -> int:
    """Run `main(argv)` (its int is the exit status; anything else means 0); a UsageError, or an
    unreachable server, is printed as one line (exit 2)."""
    try:
        rc = main(argv)
        return rc if isinstance(rc, int) else 0
    except UsageError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return USAGE_EXIT
    except errors.PolicyError as exc:  # the server went away or refused: one line, not a traceback
        print(f"{prog}: policy server: {type(exc).__name__}: {str(exc)[:500]}", file=sys.stderr)
        return USAGE_EXIT
    except WorkerStartError as exc:  # its message names the worker's own error
        print(f"{prog}: {str(exc)[:500]}", file=sys.stderr)
        return USAGE_EXIT
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def _silent_server(url: str, wait_s: float, exc: Exception) -> str:
    """Why nothing answered at `url`, with the likely fix (a wrong scheme looks like a dead server)."""
    text = str(exc)
    host_port = url.split("://", 1)[-1]
    if "HTTP/2" in text and url.startswith("grpc://"):
        return (
            f"{url} answered, but not in gRPC: this looks like a ZeroMQ endpoint; use zmq://{host_port} "
            "(palm-serve's ZeroMQ port, 5555 by default)"
        )
    hint = ""
    if url.startswith("zmq://") and isinstance(exc, errors.DeadlineExceeded):
        hint = f" (if {host_port} is palm-serve's gRPC port, 50051 by default, use grpc://{host_port})"
    return (
        f"no policy server answered at {url} within {max(wait_s, 0):g} s ({type(exc).__name__}: {text[:200]}); "
        f"start one with palm-serve, or check the address{hint}"
    )


def connect(url: str, wait_s: float, flag: str = "--server", prog: str | None = None, **kwargs: Any):
    """`PolicyClient.connect(url, wait_s, **kwargs)` for a CLI: says that it waits (on stderr, when
    it may wait long), and answers a bad or silent address with a UsageError naming `flag`."""
    from palm_client import PolicyClient

    end = time.monotonic() + wait_s
    try:
        try:  # a server that is up answers at once: no message
            return PolicyClient.connect(url, wait_s=min(wait_s, 1.0), **kwargs)
        except (errors.Unavailable, errors.DeadlineExceeded):
            if time.monotonic() >= end:
                raise
        print(
            f"{prog + ': ' if prog else ''}waiting for the server at {url} (up to {wait_s:g} s)",
            file=sys.stderr,
            flush=True,
        )
        return PolicyClient.connect(url, wait_s=max(end - time.monotonic(), 0.1), **kwargs)
    except ValueError as exc:
        raise UsageError(flag, str(exc)) from None
    except (errors.Unavailable, errors.DeadlineExceeded) as exc:
        raise UsageError(flag, _silent_server(url, wait_s, exc)) from None
    except errors.PolicyError as exc:
        raise UsageError(flag, f"the server at {url} refused: {type(exc).__name__}: {str(exc)[:300]}") from None
