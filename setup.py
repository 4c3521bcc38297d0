"""Build hook: compile the simulator's hot-path modules with Cython, from the same sources.

Everything else about the package is in ``pyproject.toml``. The modules in
:data:`common.accel.COMPILED_MODULES` (robot dynamics, observers, controllers, station
cores, channel, simulator loop) are plain Python; when Cython and a C compiler are present
they are also compiled to extension modules, which the import system prefers, with the C
types declared in the ``.pxd`` beside each. Same source, same results (``-ffp-contract=off``
keeps the floating-point operations those of the source), about 2.5x faster
(benchmarks/bench_sim.py). Without a compiler the build warns and the package runs as
pure Python; ``TELEOP_PURE_PYTHON=1`` at build time skips the
compilation, at run time ignores compiled modules (see :mod:`common.accel`).
"""

import json
import os
import sys
import time

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common.accel import (  # noqa: E402
    BUILT_SOURCES_FILE,
    COMPILED_MODULES,
    PURE_ENV,
    source_digest,
)


class BuildExtRecordingSources(build_ext):
    """``build_ext`` that records the digest of each source it compiled (common.accel).

    Only extensions written by this run are recorded; an optional extension that failed to
    build keeps its old record, so a stale binary beside an edited source is not used.
    """

    def run(self) -> None:
        """Build, then record the sources of the extensions written by this run."""
        started = time.time()
        super().run()
        for ext in self.extensions:
            target = self.get_ext_fullpath(ext.name)
            record = os.path.join(os.path.dirname(target), BUILT_SOURCES_FILE)
            sources = {}
            if os.path.exists(record):
                with open(record) as f:
                    sources = json.load(f)
            if not (os.path.exists(target) and os.path.getmtime(target) >= started - 1.0):
                continue  # not written now: failed, or up to date and already recorded
            sources[ext.name] = source_digest(ext.name.replace(".", "/") + ".py")
            with open(record, "w") as f:
                json.dump(sources, f, indent=1, sort_keys=True)


def compiled_extensions() -> list:
    """Cython extensions of the hot modules, or none (pure Python build)."""
    if os.environ.get(PURE_ENV):
        return []
    try:
        from Cython.Build import cythonize
    except ImportError:
        print("teleop: Cython not available, installing pure Python", file=sys.stderr)
        return []
    extensions = cythonize(
        [Extension(name, [name.replace(".", "/") + ".py"]) for name in COMPILED_MODULES],
        build_dir="build/cython",
        language_level=3,
        quiet=True,
        compiler_directives={
            # `x: float` annotations become C doubles; functions stay ordinary callables.
            "annotation_typing": True,
            "embedsignature": True,
        },
    )
    for ext in extensions:
        ext.optional = True  # no compiler: warn and keep the pure Python module
        ext.extra_compile_args = ["-O2", "-g0", "-ffp-contract=off"]
    return extensions


setup(
    ext_modules=compiled_extensions(),
    cmdclass={"build_ext": BuildExtRecordingSources},
    options={"build_ext": {"parallel": os.cpu_count() or 1}},
)
