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


def load_config(path: str | None, sets: list[str] | None = None, **run: Any) -> Config:
    """The configuration of a command: defaults, the TOML file (if any), ``--set``, flags."""
    text = read_text(path, "config file") if path else None
    return resolve(text, sets, source=str(path), **run)


def load_profiles(spec: str) -> tuple[ChannelProfile, ChannelProfile]:
    """``(m2s, s2m)`` of a ``--delay`` argument (SPEC or FILE.toml; files read here)."""
    return parse_profile_argument(spec, read_profile_file)


def read_profile_file(path: Path) -> str:
    """The text of a file a delay spec names (a TOML profile or a trace CSV)."""
    return read_text(path, "profile file" if path.suffix.lower() == ".toml" else "trace file")
