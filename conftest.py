"""Doctest collection of the ``bayesrisk`` package.

pyproject.toml runs pytest with ``--doctest-modules`` over ``tests`` and ``bayesrisk``, so
every ``>>>`` example in the package runs with the tests. A module whose examples (or whose
import) need an optional extra is reported as skipped, with the extra named, when that extra
is not installed. ``bayesrisk/stereo/data`` (bundled scenes and model files) holds no code.
"""
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent

collect_ignore = ["bayesrisk/stereo/data"]

#: package module -> (the import its examples or its own import need, the extra that installs it)
NEEDS_EXTRA = {
    "bayesrisk/neighbors/faiss_index.py": ("faiss", "scale"),
    "bayesrisk/neighbors/_select_numba.py": ("numba", "fast"),
    "bayesrisk/scale/dask.py": ("dask", "scale"),
}


def _installed(module):
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


class _NeedsExtra(pytest.File):
    """Stands in for the doctests of a module whose extra is missing: one skipped collector."""

    def __init__(self, *, reason, **kwargs):
        super().__init__(**kwargs)
        self.reason = reason

    def collect(self):
        pytest.skip(self.reason)


@pytest.hookimpl(hookwrapper=True)
def pytest_collect_file(file_path, parent):
    outcome = yield
    path = file_path.resolve()
    rel = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else None
    if rel in NEEDS_EXTRA and not _installed(NEEDS_EXTRA[rel][0]):
        module, extra = NEEDS_EXTRA[rel]
        outcome.force_result([_NeedsExtra.from_parent(
            parent, path=file_path, reason=f"{rel} needs {module}: pip install 'bayesrisk[{extra}]'")])
