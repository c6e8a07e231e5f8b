"""Shared test setup.

Daemons started by tests put their command socket under a throw-away runtime directory, never
in the machine's /run/pointd, so a test run and a real daemon on the same laptop never meet.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator

import pytest


@pytest.fixture(scope="session", autouse=True)
def _private_runtime_directory() -> Iterator[None]:
    old = os.environ.get("RUNTIME_DIRECTORY")
    with tempfile.TemporaryDirectory(prefix="pointd-run-") as tmp:
        os.environ["RUNTIME_DIRECTORY"] = tmp
        yield
    if old is None:
        os.environ.pop("RUNTIME_DIRECTORY", None)
    else:
        os.environ["RUNTIME_DIRECTORY"] = old
