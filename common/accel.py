"""Which hot-path modules run compiled, and the fallback to their sources.

``setup.py`` compiles :data:`COMPILED_MODULES` with Cython when it can (same source files,
same results). A ``.pxd`` beside a source gives its C types (Cython's augmenting
declarations); the compiled modules call each other through them, so they are used
together or not at all. Python imports an extension module in preference to the ``.py``
beside it, so an out-of-date extension would silently run old code after an edit or a
``git pull``. The build records a SHA-256 of every source (``.py`` plus ``.pxd``) it
compiled (:data:`BUILT_SOURCES_FILE` beside the extensions). :func:`install` (called by
``common/__init__.py``) puts a finder in front that loads all the sources instead, with a
warning naming the modules, when any of them no longer matches that record or has no
extension, and always when the environment variable ``TELEOP_PURE_PYTHON`` is set (a
non-empty value). Standard library only: the build imports this module.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
import warnings
from types import ModuleType

# The modules the simulator loop (and a station period) runs every period; setup.py
# compiles them, tools/pxdgen.py derives their declarations.
COMPILED_MODULES = (
    "common.messages",
    "common.model.robots",
    "common.control.operator",
    "common.model.environment",
    "common.model.devices",
    "common.control.dob",
    "common.control.smo",
    "common.control.force",
    "common.control.controllers",
    "common.channel.models",
    "common.station.playout",
    "common.station.slave",
    "common.station.master",
    "common.sim",
)
PURE_ENV = "TELEOP_PURE_PYTHON"
# Written by setup.py next to the extensions: {module: sha256 of the compiled source}.
BUILT_SOURCES_FILE = "_compiled_sources.json"
_HERE = os.path.dirname(os.path.abspath(__file__))


def source_digest(py_path: str) -> str:
    """SHA-256 of a module's source and of its ``.pxd`` declarations, if any."""
    digest = hashlib.sha256()
    with open(py_path, "rb") as f:
        digest.update(f.read())
    pxd_path = py_path[: -len(".py")] + ".pxd"
    if os.path.exists(pxd_path):
        with open(pxd_path, "rb") as f:
            digest.update(b"\0pxd\0" + f.read())
    return digest.hexdigest()


def _paths(name: str) -> tuple[str, list[str]]:
    """Source path and existing extension paths of a module of this package."""
    stem = os.path.join(_HERE, *name.split(".")[1:])
    exts = [stem + s for s in importlib.machinery.EXTENSION_SUFFIXES if os.path.exists(stem + s)]
    return stem + ".py", exts


@functools.cache
def _built_digests() -> dict[str, str]:
    try:
        with open(os.path.join(_HERE, BUILT_SOURCES_FILE), encoding="utf-8") as f:
            return dict(json.load(f))
    except (OSError, ValueError, TypeError):
        return {}


def _is_stale(name: str, src: str) -> bool:
    """Whether the extension of ``name`` was compiled from another version of ``src``."""
    return source_digest(src) != _built_digests().get(name)


def _extension_states() -> dict[str, str]:
    """For each hot module with a source: ``current``, ``stale`` or ``missing`` extension."""
    out = {}
    for name in COMPILED_MODULES:
        src, exts = _paths(name)
        if os.path.exists(src):
            out[name] = "missing" if not exts else ("stale" if _is_stale(name, src) else "current")
    return out


def stale_extensions() -> list[str]:
    """Modules with an extension compiled from another version of their source."""
    return [name for name, state in _extension_states().items() if state == "stale"]


def _unusable_extensions() -> list[str]:
    """Hot modules whose extension is missing or stale (empty: the compiled set is usable)."""
    return [name for name, state in _extension_states().items() if state != "current"]


class _SourceWhenStale(importlib.abc.MetaPathFinder):
    """Loads the ``.py`` of every hot module when their extensions must not be used."""

    def __init__(self) -> None:
        self._decided: bool | None = None  # whether the extensions are used

    def _use_extensions(self) -> bool:
        if self._decided is None:
            unusable = _unusable_extensions()
            self._decided = not unusable
            if unusable and len(unusable) < len(COMPILED_MODULES):
                warnings.warn(
                    f"{', '.join(unusable)}: not compiled from the current source, running "
                    "the sources of all hot modules (pip install -e . compiles them again)",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return self._decided

    def find_spec(
        self, fullname: str, path: object = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in COMPILED_MODULES:
            return None
        src, exts = _paths(fullname)
        if not exts or not os.path.exists(src):
            return None  # nothing compiled (or no source): the normal finders decide
        if not os.environ.get(PURE_ENV) and self._use_extensions():
            return None  # all compiled from these very sources: the extension is used
        return importlib.util.spec_from_file_location(fullname, src)


def install() -> None:
    """Put the stale-extension finder first on ``sys.meta_path`` (idempotent)."""
    if not any(isinstance(f, _SourceWhenStale) for f in sys.meta_path):
        sys.meta_path.insert(0, _SourceWhenStale())


def compiled_modules() -> dict[str, bool]:
    """For each hot module, whether the loaded (or next loaded) one is compiled."""
    out = {}
    for name in COMPILED_MODULES:
        module = sys.modules.get(name)
        if module is None:
            module = importlib.import_module(name)
        out[name] = not (module.__file__ or "").endswith(".py")
    return out


def build_mode() -> str:
    """``compiled``, ``pure`` or ``partly compiled``: how the hot path runs."""
    flags = set(compiled_modules().values())
    if flags == {True}:
        return "compiled"
    return "pure" if flags == {False} else "partly compiled"
