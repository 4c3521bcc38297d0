"""Argparse pieces every command shares: one-line errors and checked number types.

Standard library only, so that light commands (``teleop-certs``) do not import numpy.
"""

from __future__ import annotations

import argparse
import math
from typing import NoReturn

from common.errors import UserError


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
