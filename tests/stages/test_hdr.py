"""The hdr stage on a capture of bracketed 8-bit sRGB shots of known HDR images."""
import importlib.util
import json

import numpy as np
import pytest

from pipeline import imageio, runner, usdio
from pipeline.acquisition import scenes
from pipeline.stages import hdr as hdr_stage

EXPOSURES = (1 / 16, 1.0, 16.0)  # 8 stops from the shortest to the longest
WIDTH, HEIGHT = 160, 120


def make_capture(tmp_path, color_space="srgb_tx", bracketed=(0, 1), curve=None):
    """Two or three shots; shots in ``bracketed`` get brackets, others a single linear EXR."""
    vertices, faces = scenes.icosphere(2, 0.05)
    scenes.write_mesh(tmp_path / "mesh.ply", vertices, faces)
    truths, shots = [], []
    for index, world_to_camera in enumerate(scenes.ring_cameras(3, 0.4)):
        truth = scenes.hdr_test_image(HEIGHT, WIDTH, seed=index)
        truth[:6, :6] = 100.0  # clipped in every bracket
        shot = {"camera": scenes.camera_dict(world_to_camera, WIDTH, HEIGHT, 300.0),
                "light": {"position": [0.3, 0.1, 0.4]}}
        if index in bracketed:
            shot["brackets"] = scenes.write_brackets(tmp_path, f"shot{index}", truth, EXPOSURES, curve=curve)
        else:
            imageio.write_image(tmp_path / f"images/single{index}.exr", truth * 0.5)
            shot["image"], shot["exposure"] = f"images/single{index}.exr", 0.5
        truths.append(truth)
        shots.append(shot)
    manifest = scenes.write_manifest(tmp_path, "hdrtest", "mesh.ply", shots, color_space=color_space)
    if color_space != "lin_rec709" and len(bracketed) < 3:
        # The single image is linear: the manifest's colour space covers every file, so keep
        # single-image shots only where the capture's colour space is linear.
        data = json.loads(manifest.read_text())
        data["shots"] = [s for i, s in enumerate(data["shots"]) if i in bracketed]
        manifest.write_text(json.dumps(data))
        truths = [t for i, t in enumerate(truths) if i in bracketed]
    return scenes.ingest(manifest, tmp_path / "out"), truths


def well_exposed(truth, curve=None):
    good = np.zeros(truth.shape[:2], dtype=bool)
    for exposure in EXPOSURES:
        codes = scenes.encode_bracket(truth, exposure, curve=curve) / 255.0
        good |= ((codes > 0.1) & (codes < 0.9)).all(axis=2)
    return good


def merged_images(folder):
    stage = folder.open_stage()
    settings = usdio.capture_settings(stage)
    return [imageio.read_linear(shot.image, settings["color_space"], settings["saturation"])
            for shot in usdio.read_shots(stage)], usdio.read_shots(stage), settings


def test_brackets_become_linear_exr_within_2_percent(tmp_path):
    folder, truths = make_capture(tmp_path)
    result = runner.run_stage(folder, "hdr")
    assert result["status"] == "ran"
    assert result["figures"]["merged_shots"] == 2
    images, shots, settings = merged_images(folder)
    assert settings == {"color_space": "lin_rec709", "saturation": None}
    for (pixels, clipped), shot, truth in zip(images, shots, truths):
        assert shot.image.suffix == ".exr" and shot.image.parent == folder.path / "data" / "hdr"
        assert shot.exposure == 1.0 and len(shot.brackets) == 3  # originals still listed
        mask = well_exposed(truth) & ~clipped
        error = np.sqrt(np.mean(((pixels[mask] - truth[mask]) / truth[mask]) ** 2))
        assert error < 0.02, (shot.name, error)
        # Clipped in every bracket -> reported clipped when read back.
        assert clipped[:6, :6].all() and clipped.sum() == 36
    # Re-running with the same input is skipped.
    assert runner.run_stage(folder, "hdr")["status"] == "skipped"


def test_mixed_capture_is_written_in_the_working_space(tmp_path):
    # Shot 0 bracketed (linear 8-bit PNGs), shots 1 and 2 single linear EXRs at exposure 0.5.
    folder, truths = make_capture(tmp_path, color_space="lin_rec709", bracketed=(0,), curve=lambda x: x)
    runner.run_stage(folder, "hdr", hdr_stage.Config(working_space="acescg"))
    images, shots, settings = merged_images(folder)
    assert settings["color_space"] == "acescg"
    assert all(shot.image.parent == folder.path / "data" / "hdr" for shot in shots)
    stored, _ = imageio.read_raw(shots[2].image)
    # Exposure divided out and converted to ACEScg ...
    assert np.allclose(stored, imageio.convert_colour(truths[2], "lin_rec709", "acescg"), rtol=1e-4)
    # ... and read back into lin_rec709 by the readers of later stages.
    pixels, clipped = images[2]
    assert not clipped.any()  # a float file without saturation never clips
    assert np.allclose(pixels, truths[2], rtol=1e-3)


def test_unknown_colour_space_recovers_the_response(tmp_path):
    curve = lambda x: (x / (x + 0.25) * 1.25) ** (1 / 1.3)
    folder, truths = make_capture(tmp_path, color_space="unknown", curve=curve)
    result = runner.run_stage(folder, "hdr")
    assert result["figures"]["response"] == "recovered"
    assert (folder.path / "data/hdr/response.npy").is_file()
    images, shots, _ = merged_images(folder)
    scales = []
    for (pixels, clipped), truth in zip(images, truths):
        mask = well_exposed(truth, curve) & ~clipped
        scale = np.median(pixels[mask] / truth[mask])
        scales.append(scale)
        error = np.sqrt(np.mean(((pixels[mask] / scale - truth[mask]) / truth[mask]) ** 2))
        assert error < 0.035, error
    # One response for the capture: the same (arbitrary) scale in every shot.
    assert abs(scales[0] / scales[1] - 1) < 0.01


def test_not_applicable_without_brackets(tmp_path):
    vertices, faces = scenes.icosphere(1, 0.05)
    scenes.write_mesh(tmp_path / "mesh.ply", vertices, faces)
    imageio.write_image(tmp_path / "images/a.exr", np.ones((HEIGHT, WIDTH, 3), np.float32))
    shot = {"camera": scenes.camera_dict(scenes.ring_cameras(1, 0.4)[0], WIDTH, HEIGHT, 300.0),
            "light": {"position": [0.3, 0.1, 0.4]}, "image": "images/a.exr"}
    folder = scenes.ingest(scenes.write_manifest(tmp_path, "plain", "mesh.ply", [shot]), tmp_path / "out")
    assert runner.run_stage(folder, "hdr")["status"] == "not applicable"
    assert not folder.layer("hdr").exists()


def test_bad_working_space_is_refused(tmp_path):
    folder, _ = make_capture(tmp_path)
    with pytest.raises(runner.StageError, match="working_space"):
        runner.run_stage(folder, "hdr", hdr_stage.Config(working_space="no_such_space"))
    assert not folder.layer("hdr").exists()


@pytest.mark.e2e
@pytest.mark.skipif(importlib.util.find_spec("pipeline.evaluate") is None
                    or importlib.util.find_spec("pipeline.synth") is None
                    or runner.stage_module("fit") is None or runner.stage_module("asset") is None,
                    reason="needs pipeline.synth, pipeline.evaluate and the fit/asset stages")
def test_bracketed_capture_relights_within_1_3x_of_exr(tmp_path):
    """Whole pipeline on a bracketed capture vs the same capture as EXR (issue 6)."""
    from pipeline import evaluate, synth

    errors = {}
    for name, brackets in (("exr", None), ("bracketed", len(EXPOSURES))):
        root = tmp_path / name
        manifest = synth.write_capture(root / "capture", synth.SynthConfig(brackets=brackets))
        folder = scenes.ingest(manifest, root / "out")
        runner.run_pipeline(folder)
        report = evaluate.evaluate_asset(folder.interface, root / "capture" / "heldout.json",
                                         root / "evaluate", progress=False)
        errors[name] = report["mean_relight_error"]
    print("relighting errors", errors)
    assert errors["bracketed"] <= 1.3 * errors["exr"], errors
