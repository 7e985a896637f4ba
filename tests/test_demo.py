"""The README's main job (`make demo` = `svbrdf demo`): synth -> run -> evaluate -> report."""
from __future__ import annotations

import json
import math

from pipeline.cli import main
from pipeline.commands import run_demo
from pipeline.synth import SynthConfig


def test_demo_end_to_end(tmp_path, capsys):
    config = SynthConfig(shape="blob", shots=12, heldout=2, width=96, height=96, materials=2, subdivisions=3)
    result = run_demo(tmp_path, synth_config=config, materials=2)
    assert result["asset"].is_file()
    evaluation = json.loads(result["evaluation"].read_text())
    assert len(evaluation["shots"]) == 2 and math.isfinite(evaluation["mean_relight_error"])
    # a reconstruction must beat the trivial one (a black render has error ~ 1)
    assert evaluation["mean_relight_error"] < 0.5
    page = result["report"].read_text()
    for text in ("1-RMS", "F-RMS", "clusters.png", "weights.png", "clusters_view.png", "_compare.png", "<svg"):
        assert text in page, text
    for picture in ("clusters.png", "weights.png", "clusters_view.png"):
        assert (result["report"].parent / "report" / picture).stat().st_size > 100
    # a second run is all skips (same input, same output)
    capsys.readouterr()
    assert main(["run", str(tmp_path / "capture" / "capture.json"), "-o", str(tmp_path / "assets"),
                 "--fit-materials", "2"]) == 0
    out = capsys.readouterr().out
    assert " ran " not in out and "skipped" in out
