"""Shared helpers of the benchmarks: the tests' scenarios, scratch folders, figure lines.

The multi-process tests keep their scenarios in functions (``run_*`` in ``tests/``) that
return what the run logged; a test checks order, counts and values on it, a benchmark
prints the timing figures of the same run. :func:`use_tests` makes them importable, as
``tests/conftest.py`` does under pytest.
"""

from __future__ import annotations

import contextlib
import math
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def use_tests() -> None:
    """Put the checkout and its ``tests/`` first on ``sys.path``."""
    for p in (REPO, REPO / "tests"):
        if str(p) not in sys.path:
            sys.path.insert(0, str(p))


@contextlib.contextmanager
def scratch(prefix: str, keep: bool = False) -> Iterator[Path]:
    """A temporary folder for one run's logs; removed after unless ``keep``."""
    if keep:
        path = Path(tempfile.mkdtemp(prefix=prefix))
        print(f"(logs kept in {path})", flush=True)
        yield path
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as d:
        yield Path(d)


def figure(name: str, values: Sequence[float], unit: str = "ms", scale: float = 1e3) -> None:
    """Print one line: the figure over the runs (median, min, max), in ``unit``."""
    v = sorted(x * scale for x in values if x is not None and not math.isnan(x))
    if not v:
        print(f"{name}: no value", flush=True)
        return
    med = v[len(v) // 2] if len(v) % 2 else (v[len(v) // 2 - 1] + v[len(v) // 2]) / 2
    u = f" {unit}" if unit else ""
    print(
        f"{name}: median {med:.4g}{u}, min {v[0]:.4g}, max {v[-1]:.4g} ({len(v)} runs)", flush=True
    )


def repeat(n: int, run: Callable[[int], dict], label: str) -> list[dict]:
    """Call ``run(i)`` for i < n; a failed run is reported and skipped, not fatal."""
    out = []
    for i in range(n):
        try:
            out.append(run(i))
        except Exception as exc:  # noqa: BLE001 - a failed run is a result too
            print(f"{label} run {i} failed: {type(exc).__name__}: {exc}", flush=True)
    return out
