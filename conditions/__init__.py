"""Named run conditions: TOML configuration files applied before ``--config`` and ``--set``.

``--condition NAME`` (``teleop-sim``, ``-compare``, ``-sweep``, ``-demo`` and both stations)
takes ``conditions/NAME.toml``; ``--condition FILE.toml`` takes a file of the same form. Each
file is a configuration file (the sections of ``common.config``); its name is recorded as
``run.condition`` in every summary and log. What each one models, and the sources of its
values: ``docs/conditions.md``.
"""

from __future__ import annotations

from importlib.resources import files


def condition_names() -> list[str]:
    """The shipped conditions, by name."""
    return sorted(
        p.name.removesuffix(".toml") for p in files(__name__).iterdir() if p.name.endswith(".toml")
    )


def condition_text(name: str) -> str:
    """The TOML text of the shipped condition ``name``."""
    return files(__name__).joinpath(f"{name}.toml").read_text(encoding="utf-8")
