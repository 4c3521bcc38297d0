"""Reading the files users name (configurations, delay profiles, traces) at the edge.

The core parses text; the commands read it here, so that a missing or unreadable file is
one clear line and never a traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from common.channel.models import ChannelProfile
from common.channel.spec import parse_profile_argument
from common.config import Config, resolve
from common.errors import UserError


def read_text(path: Path | str, what: str = "file") -> str:
    """The UTF-8 text of ``path``.

    Raises:
        UserError: Missing, unreadable or not UTF-8, in one line naming the file.
    """
    p = Path(path).expanduser()
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{what} {str(p)!r} not found") from None
    except IsADirectoryError:
        raise UserError(f"{what} {str(p)!r} is a directory") from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise UserError(f"cannot read {what} {str(p)!r}: {reason}") from None


def load_config(
    path: str | None, sets: list[str] | None = None, *, condition: str | None = None, **run: Any
) -> Config:
    """A command's configuration: defaults, the condition, the TOML file, ``--set``, flags.

    Args:
        path: ``--config FILE.toml`` (None: none).
        sets: ``--set SECTION.KEY=VALUE`` overrides.
        condition: ``--condition NAME|FILE`` (None: the defaults, "ideal").
        **run: ``run`` fields given by flags (None: not given).
    """
    text = read_text(path, "config file") if path else None
    named = load_condition(condition) if condition else None
    return resolve(text, sets, source=str(path), condition=named, **run)


def load_condition(spec: str) -> tuple[str, str]:
    """``(name, TOML text)`` of ``--condition NAME|FILE``.

    A NAME is one of the conditions shipped in the ``conditions`` package
    (``conditions/NAME.toml``); anything ending in ``.toml`` or naming a path is a file,
    whose stem is its name.

    Raises:
        UserError: An unknown name, or a file that cannot be read.
    """
    from conditions import condition_names, condition_text  # noqa: PLC0415

    if spec.lower().endswith(".toml") or "/" in spec or "\\" in spec:
        return Path(spec).stem, read_text(spec, "condition file")
    if spec not in condition_names():
        raise UserError(
            f"unknown condition '{spec}' (choose from {', '.join(condition_names())}, "
            "or give a FILE.toml)"
        )
    return spec, condition_text(spec)


def load_profiles(spec: str) -> tuple[ChannelProfile, ChannelProfile]:
    """``(m2s, s2m)`` of a ``--delay`` argument (SPEC or FILE.toml; files read here)."""
    return parse_profile_argument(spec, read_profile_file)


def read_profile_file(path: Path) -> str:
    """The text of a file a delay spec names (a TOML profile or a trace CSV)."""
    return read_text(path, "profile file" if path.suffix.lower() == ".toml" else "trace file")
