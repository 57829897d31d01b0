"""What every subcommand shares: `UserError` and the parsing of argument values.

Subcommands parse their values themselves (their arguments are plain strings) so that
every bad argument is one `UserError` line: argparse's own errors print the usage too.
"""

from __future__ import annotations

import math


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2, no traceback."""


def parse_int(name: str, text: str | None, minimum: int) -> int:
    if text is None:
        raise UserError(f"--{name} is required")
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"--{name} must be an integer, got {text!r}") from None
    if value < minimum:
        raise UserError(f"--{name} must be >= {minimum}, got {value}")
    return value


def parse_positive_float(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"--{name} must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"--{name} must be positive, got {text}")
    return value


def parse_float_list(name: str, text: str) -> tuple[float, ...]:
    """"0,-2,-4" -> (0.0, -2.0, -4.0); a UserError naming the flag otherwise."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UserError(f"--{name} must be comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise UserError(f"--{name} must be comma-separated finite numbers, got {text!r}")
    return values
