"""Shared test fixtures: the lab's data folder (skipped with a reason when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

# Two cores: keep torch from oversubscribing them when tests run beside other work.
torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture
def shared_data() -> Path:
    """Path to ../shared/data, or skip: a user's fresh clone has no ../shared."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"the lab's data folder {SHARED_DATA} is absent (only in the dev workspace)")
    return SHARED_DATA


@pytest.fixture
def no_bench_session_left():
    """The test must leave no bench session open (nothing driven, nothing held)."""
    from microdreamer.bench import session as session_mod

    assert not session_mod._SESSIONS, "a previous test left a bench open"
    yield
    left = list(session_mod._SESSIONS)
    # Close what was left so one failure does not cascade, then fail this test.
    for entry in list(session_mod._SESSIONS.values()):
        entry[0].close()
    session_mod._SESSIONS.clear()
    assert not left, f"the package left bench session(s) open: {left}"
