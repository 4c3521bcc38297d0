"""Build hook: compile the simulator's hot-path modules with Cython, from the same sources.

Everything else about the package is in ``pyproject.toml``. The modules in
:data:`common.accel.COMPILED_MODULES` (robot dynamics, devices, observers, controllers,
station periods, channel, simulator loop) are plain Python; when Cython and a C compiler
are present they are also compiled to extension modules, which the import system prefers.
Their C types come from the sources' annotations: ``tools/pxdgen.py`` writes the ``.pxd``
beside each before Cython runs (``docs/compiled.md``). Same source, same results
(``-ffp-contract=off`` keeps the floating-point operations those of the source), about
2.5x faster (``benchmarks/bench_sim.py``). Without a compiler the build warns and the
package runs as pure Python; ``TELEOP_PURE_PYTHON=1`` at build time skips the
compilation, at run time ignores compiled modules (see :mod:`common.accel`).
"""

import json
import os
import sys
import time

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, ROOT)
from common.accel import (  # noqa: E402
    BUILT_SOURCES_FILE,
    COMPILED_MODULES,
    PURE_ENV,
    source_digest,
)
from tools.pxdgen import project_sources, write_all  # noqa: E402


class BuildExtRecordingSources(build_ext):
    """``build_ext`` that records the digest of each source it compiled (common.accel).

    Only extensions written by this run are recorded; an optional extension that failed to
    build keeps its old record, so a stale binary beside an edited source is not used.
    """

    def run(self) -> None:
        """Build, then record the sources of the extensions written by this run."""
        started = time.time()
        super().run()
        # One record for the package, beside common/__init__ (common.accel reads it there).
        record = os.path.join(
            os.path.dirname(self.get_ext_fullpath("common.messages")), BUILT_SOURCES_FILE
        )
        sources = {}
        if os.path.exists(record):
            with open(record, encoding="utf-8") as f:
                sources = json.load(f)
        for ext in self.extensions:
            target = self.get_ext_fullpath(ext.name)
            if not (os.path.exists(target) and os.path.getmtime(target) >= started - 1.0):
                continue  # not written now: failed, or up to date and already recorded
            sources[ext.name] = source_digest(ext.name.replace(".", "/") + ".py")
        if sources:
            with open(record, "w", encoding="utf-8") as f:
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
    write_all(project_sources(ROOT, COMPILED_MODULES), ROOT)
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
