"""Test-wide settings: nothing leaves the machine, and torch uses the two cores predictably."""

from __future__ import annotations

import os

# Read by huggingface_hub at import time, so set before anything imports it.
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TQDM_DISABLE", "1")

import pytest
import torch

# FICC_TEST_THREADS=1 helps on a loaded machine: an OpenMP team of two stalls at every barrier there.
torch.set_num_threads(int(os.environ.get("FICC_TEST_THREADS", min(2, os.cpu_count() or 1))))


@pytest.fixture(autouse=True)
def _isolated_hf_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test gets an empty Hugging Face cache, so nothing a test relies on comes from the user's."""
    monkeypatch.setenv("HF_HOME", str(tmp_path_factory.mktemp("hf_home")))
