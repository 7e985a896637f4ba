"""Shared fixtures: the shared captures beside the checkout, small temporary captures."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import pipeline  # noqa: F401  (registers the USD schema before any stage is opened)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
BLOB = SHARED / "captures" / "blob"
BALL = SHARED / "captures" / "diligent_ball"


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is not beside the checkout")
    return path


@pytest.fixture(scope="session")
def blob_dir() -> Path:
    return require(BLOB)


@pytest.fixture(scope="session")
def ball_dir() -> Path:
    return require(BALL)


@pytest.fixture
def small_capture(tmp_path, blob_dir) -> Path:
    """A copy of the blob capture reduced to 3 shots, in a writable folder (for bad-input tests)."""
    folder = tmp_path / "capture"
    (folder / "images").mkdir(parents=True)
    data = json.loads((blob_dir / "capture.json").read_text())
    data["shots"] = data["shots"][:3]
    for shot in data["shots"]:
        shutil.copy(blob_dir / shot["image"], folder / shot["image"])
    shutil.copy(blob_dir / "mesh.ply", folder / "mesh.ply")
    (folder / "capture.json").write_text(json.dumps(data, indent=1))
    return folder / "capture.json"


def write_json(path: Path, data) -> Path:
    path.write_text(json.dumps(data, indent=1))
    return path
