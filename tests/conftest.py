"""Shared pytest configuration: the tests' own modules (tests/) are importable."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
