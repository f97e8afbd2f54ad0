"""A script of ``benchmarks/`` imported by its file path, for the tests of its pure parts.

The benchmarks are scripts, not a package: each test gets a fresh module under its own name, so
that module state (such as a loader's cache) never carries from one test module to another."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

__all__ = ["BENCHMARKS", "load_benchmark_script"]

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark_script(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` executed as a new module ``<name>_under_test``."""
    spec = importlib.util.spec_from_file_location(f"{name}_under_test", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
