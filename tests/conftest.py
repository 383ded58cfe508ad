"""Shared fixtures. The real Dagon log is found through $AUV_DAGON_CSV or ../shared/data; tests that
need it fail (not skip) when it is missing, so CI cannot pass without it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DAGON = ROOT.parent / "shared" / "data" / "dagon_dataset.csv"


@pytest.fixture(scope="session")
def dagon_csv() -> Path:
    path = Path(os.environ.get("AUV_DAGON_CSV") or DEFAULT_DAGON)
    if not path.is_file():
        pytest.fail(f"the real Dagon log is needed: {path} does not exist (set AUV_DAGON_CSV)")
    return path


@pytest.fixture(scope="session")
def dagon(dagon_csv):
    from dynamics.data import load_dagon

    return load_dagon(dagon_csv)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def write_csv(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
