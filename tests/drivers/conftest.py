"""Fixtures for the driver tests."""

from __future__ import annotations

import logging

import pytest


@pytest.fixture(autouse=True)
def _riftd_logging_propagates():
    """`riftd.cli.main` run in-process (its setup_logging) makes the "riftd" logger stop propagating,
    which hides later tests' log records from caplog: every test here starts and ends with the default."""
    logger = logging.getLogger("riftd")
    logger.handlers[:], logger.level, logger.propagate = [], logging.NOTSET, True
    yield
    logger.handlers[:], logger.level, logger.propagate = [], logging.NOTSET, True
