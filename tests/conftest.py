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
