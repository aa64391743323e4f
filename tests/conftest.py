"""Shared test fixtures."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="module")
def isolated_stella_cache(tmp_path_factory):
    """Point ``STELLA_CACHE_DIR`` at a fresh folder for one test module, then restore it."""
    old = os.environ.get("STELLA_CACHE_DIR")
    os.environ["STELLA_CACHE_DIR"] = str(tmp_path_factory.mktemp("stella-cache"))
    yield
    if old is None:
        os.environ.pop("STELLA_CACHE_DIR", None)
    else:
        os.environ["STELLA_CACHE_DIR"] = old
