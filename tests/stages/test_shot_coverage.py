"""A shot that gives no sample (its camera looks away from the object) is warned about, naming
the shot and its image, and listed in ``report.json``; it used to pass silently."""
from __future__ import annotations

import json
import logging

import numpy as np

from pipeline import api
from pipeline.brdf.materials import MaterialFitConfig
from pipeline.runner import ObjectFolder, run_stage
from pipeline.stages import lumitexels
from pipeline.synth import SynthConfig, write_capture

CONFIG = SynthConfig(shape="sphere", shots=4, heldout=0, width=48, height=48, supersampling=1, truth_points=100)


def test_shot_seeing_nothing_is_warned_about_and_reported(tmp_path, caplog):
    manifest = write_capture(tmp_path / "capture", CONFIG)
    data = json.loads(manifest.read_text())
    # Turn shot 2's camera half a turn about its own y axis: same centre, looking away.
    matrix = np.array(data["shots"][2]["camera"]["world_to_camera"])
    data["shots"][2]["camera"]["world_to_camera"] = (np.diag([-1.0, 1.0, -1.0, 1.0]) @ matrix).tolist()
    manifest.write_text(json.dumps(data))
    folder = ObjectFolder(api.ingest(manifest, tmp_path / "out").parent)

    with caplog.at_level(logging.WARNING, logger="svbrdf"):
        result = run_stage(folder, "lumitexels", lumitexels.Config(workers=1))
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert result["figures"]["shots_without_samples"] == 1
    assert len(warnings) == 1 and "shot 2" in warnings[0] and "images/train_002.exr" in warnings[0], warnings
    assert lumitexels.shots_without_samples(folder.open_stage(), folder.name) == [
        {"shot": 2, "image": "images/train_002.exr"}]

    run_stage(folder, "fit", MaterialFitConfig(materials=1))
    report = json.loads((folder.path / "report.json").read_text())
    assert report["shots_without_samples"] == [{"shot": 2, "image": "images/train_002.exr"}]
