"""Shared test setup for the receiver's tests: every test starts with the ``occ-rx`` logger as it found it.

Calling the command line in-process (``receiver.service.cli.main``) sets that logger up as the daemon does:
its own handler, the level asked for, no propagation to the root logger.  Left so, ``caplog`` in the tests
after it captured nothing (``test_second_look.py`` then ``test_planes.py``, run in that order)."""

from __future__ import annotations

import logging

import pytest


@pytest.fixture(autouse=True)
def _occ_rx_logger_restored():
    log = logging.getLogger("occ-rx")
    saved = (list(log.handlers), log.level, log.propagate)
    yield
    log.handlers[:] = saved[0]
    log.setLevel(saved[1])
    log.propagate = saved[2]
