"""Command-line conventions every command shares: one-line errors, statuses, shared flags.

The flags several commands take (``--config``, ``--set``, ``--method``, ``--pair``,
``--connect``) are declared here once, as are the number types and exit statuses.
Standard library only (and the method registry, which is), so that light commands
(``teleop-certs``) do not import numpy.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Callable
from typing import NoReturn

from common.control.methods import method_names
from common.errors import ModelError, UserError


class UserErrorParser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors raise :class:`UserError` (one line, exit 2 in main)."""

    def error(self, message: str) -> NoReturn:
        """Turn argparse's usage error into a one-line :class:`UserError`."""
        raise UserError(message)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def add_config_arguments(parser: argparse.ArgumentParser, whose: str = "") -> None:
    """``--condition NAME|FILE``, ``--config FILE.toml``, the repeatable ``--set K=V``.

    Args:
        parser: The command's parser.
        whose: Appended to the help texts (e.g. "for both stations").
    """
    suffix = f" {whose}" if whose else ""
    parser.add_argument(
        "--condition",
        metavar="NAME|FILE",
        help="run condition applied before --config and --set: ideal, realistic, mismatch "
        f"(conditions/NAME.toml) or a FILE.toml (docs/conditions.md){suffix}",
    )
    parser.add_argument("--config", metavar="FILE.toml", help=f"TOML configuration file{suffix}")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help=f"override one setting (repeatable), e.g. --set pd.omega_n_rad_s=20{suffix}",
    )


def add_method_argument(
    parser: argparse.ArgumentParser, default: str | None = None, unset: str = ""
) -> None:
    """``--method``, one of the registered methods (``common.control.methods``).

    Args:
        parser: The command's parser.
        default: The method if the flag is not given (None: decided later, see ``unset``).
        unset: What happens without the flag when ``default`` is None, for the help text.
    """
    said = default or unset or "the configuration's, smo: the paper"
    parser.add_argument(
        "--method", choices=method_names(), default=default, help=f"control method (default {said})"
    )


def add_pair_argument(parser: argparse.ArgumentParser) -> None:
    """``--pair NAME``: which master and slave belong together (their topics' prefix)."""
    parser.add_argument("--pair", default="default", help="station pair name (default %(default)s)")


def add_connect_argument(parser: argparse.ArgumentParser, default: str | None) -> None:
    """``--connect ENDPOINT``: the relay (or router) to connect to."""
    parser.add_argument(
        "--connect",
        default=default,
        metavar="ENDPOINT",
        help="relay endpoint" + (" (default %(default)s)" if default else ""),
    )


def positive_float(text: str) -> float:
    """Argparse type: a finite number > 0."""
    v = _number(text)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    """Argparse type: a finite number >= 0."""
    v = _number(text)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def nonneg_int(text: str) -> int:
    """Argparse type: an integer >= 0."""
    v = _integer(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """Argparse type: an integer > 0."""
    v = _integer(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


# Exit statuses of every teleop command.
EXIT_OK = 0
EXIT_FAILURE = 1  # a runtime failure (a peer never appeared, an I/O error)
EXIT_USAGE = 2  # bad input: flags, configuration, profiles, files
EXIT_MODEL = 3  # the simulated model failed (a singular pantograph pose)
EXIT_INTERRUPTED = 130

# Where a Rust library raised (zenoh's errors carry them): " at /root/.cargo/.../x.rs:61."
# or "(src/x.rs:61:5)". Users need the message, not the transport's source tree.
_RUST_SOURCE = re.compile(r"\s*(?:\bat\s+\S+\.rs(?::\d+)*(?![\w/-])|\(\S+\.rs(?::\d+)*\))\.?")


def error_text(exc: BaseException | str) -> str:
    """The one line a user sees for ``exc``: no source locations, whitespace collapsed.

    Args:
        exc: The error (or its message).

    Returns:
        Its message without Rust source paths (``at /root/.cargo/...rs:338``,
        ``(src/lib.rs:12)``) on one line; the exception's type name if it has no message.
    """
    text = " ".join(_RUST_SOURCE.sub("", str(exc)).split())
    if not text and isinstance(exc, BaseException):
        text = type(exc).__name__
    return text


def guarded(
    prog: str, body: Callable[[], int], failures: tuple[type[BaseException], ...] = (OSError,)
) -> int:
    """Run a command's ``body`` and turn its errors into one line on stderr and a status.

    Bad input (:class:`UserError`) is 2, a model failure (:class:`ModelError`) 3, an
    interrupt 130, the ``failures`` (I/O errors by default) 1. Anything else is a bug and
    keeps its traceback. Messages go through :func:`error_text`.
    """
    try:
        return body()
    except UserError as exc:
        print(f"{prog}: error: {error_text(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except ModelError as exc:
        print(f"{prog}: model failure: {error_text(exc)}", file=sys.stderr)
        return EXIT_MODEL
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except failures as exc:
        print(f"{prog}: error: {error_text(exc)}", file=sys.stderr)
        return EXIT_FAILURE
