"""The small demo asset every export test reads (built once per session)."""
from __future__ import annotations

import pytest

from pipeline.commands import run_demo
from pipeline.synth import SynthConfig


@pytest.fixture(scope="session")
def demo(tmp_path_factory):
    """A small demo asset (synth -> run -> evaluate): ``(asset file, root folder)``; the held-out
    manifest is ``root/capture/heldout.json``. Tests copy it before changing anything."""
    root = tmp_path_factory.mktemp("exports")
    config = SynthConfig(shape="blob", shots=10, heldout=2, width=64, height=64, materials=2, subdivisions=3)
    result = run_demo(root, synth_config=config, materials=2)
    return result["asset"], root
