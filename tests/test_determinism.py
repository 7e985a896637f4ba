"""Same input, same bytes: two runs made at different times, or with other execution knobs."""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

import pipeline
from pipeline import imageio
from pipeline.runner import ObjectFolder, available_stages, run_stage
from pipeline.stages import capture, lumitexels
from pipeline.stages.fit import TIMINGS_FILE
from pipeline.synth import SynthConfig, write_capture

#: Files of an object folder that may differ between two runs of the same input.
WALL_CLOCK_FILES = {TIMINGS_FILE}


@pytest.fixture(scope="module")
def manifest(tmp_path_factory) -> Path:
    """A small synthetic capture with LDR brackets, so the hdr stage writes EXRs under data/."""
    config = SynthConfig(shape="sphere", shots=6, heldout=0, width=48, height=48, materials=2,
                         subdivisions=2, supersampling=1, truth_points=500, brackets=2)
    return write_capture(tmp_path_factory.mktemp("determinism") / "capture", config)


def _hashes(folder: Path) -> dict[str, str]:
    """blake2b of every file of an object folder, by path relative to it."""
    return {p.relative_to(folder).as_posix(): hashlib.blake2b(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_two_runs_at_different_times_give_the_same_bytes(manifest, tmp_path):
    # Every image format and writer the asset stage has: EXR, the uint16 TIFF index, maketx's
    # tiled copies (TIFF with MIP levels), the usdz package (zip).
    configs = dict(fit={"materials": 2}, asset={"tiled_copies": True, "usdz": True, "index_format": "tif"})
    first = pipeline.reconstruct(manifest, tmp_path / "first", **configs).parent
    time.sleep(1.1)  # OIIO's DateTime and zip times have (at most) 2 s resolution: cross a tick
    second = pipeline.reconstruct(manifest, tmp_path / "second", **configs).parent
    a, b = _hashes(first), _hashes(second)
    assert sorted(a) == sorted(b)
    written = {name.split("/")[0] for name in a}
    assert {"maps", "data", "report.json", "asset.usda", "lumitexels.usda"} <= written
    assert any(name.startswith("data/hdr/") and name.endswith(".exr") for name in a)
    for suffix in (".exr", ".tif", ".tx", ".usdz"):
        assert any(name.startswith("maps/") and name.endswith(suffix) for name in a), suffix
    differing = sorted(name for name in a if a[name] != b[name])
    assert differing == sorted(WALL_CLOCK_FILES), differing


def test_written_images_carry_no_wall_clock(tmp_path):
    """EXR, TIFF and PNG from write_image, and maketx copies, are the same bytes a tick later."""
    import OpenImageIO as oiio

    from pipeline.textures import make_tiled_copy

    pixels = np.random.default_rng(0).random((40, 40, 3)).astype(np.float32)
    files = [("a.exr", "float"), ("b.exr", "half"), ("c.tif", "float"), ("d.tif", "uint16"), ("e.png", "uint8")]

    def write_all(folder: Path) -> dict[str, bytes]:
        for name, dtype in files:
            imageio.write_image(folder / name, pixels, dtype)
        make_tiled_copy(folder / "a.exr", folder / "a.tx")
        make_tiled_copy(folder / "a.exr", folder / "flat.tx", mipmap=False)
        return {p.name: p.read_bytes() for p in folder.iterdir()}

    first = write_all(tmp_path / "first")
    time.sleep(1.1)
    second = write_all(tmp_path / "second")
    assert first == second
    source = oiio.ImageInput.open(str(tmp_path / "first" / "a.tx"))
    try:  # the pinned copy is still a mip-mapped texture with maketx's metadata
        assert source.spec().get_string_attribute("textureformat") == "Plain Texture"
        assert source.spec().get_string_attribute("oiio:AverageColor")
        assert source.seek_subimage(0, 5)
    finally:
        source.close()
    assert imageio.read_raw(tmp_path / "first" / "a.exr")[0].tobytes() == pixels.tobytes()


def test_pin_tiff_dates_refuses_other_files(tmp_path):
    path = tmp_path / "x.exr"
    imageio.write_image(path, np.zeros((4, 4, 3), np.float32))
    with pytest.raises(imageio.ImageError, match="x.exr: not a classic TIFF"):
        imageio.pin_tiff_dates(path)


# --------------------------------------------------------------------------- execution knobs
def _upstream(manifest: Path, out: Path) -> ObjectFolder:
    """An object folder with every stage before lumitexels done (hdr merges the brackets)."""
    folder = ObjectFolder(out / json.loads(manifest.read_text())["name"])
    folder.path.mkdir(parents=True)
    run_stage(folder, "capture", capture.Config(manifest=manifest))
    for name in available_stages()[1:available_stages().index("lumitexels")]:
        run_stage(folder, name)
    return folder


def _lumitexels(upstream: ObjectFolder, out: Path, config: lumitexels.Config) -> ObjectFolder:
    """A copy of ``upstream`` (an object folder moved elsewhere) with the lumitexel stage run."""
    folder = ObjectFolder(out / upstream.name)
    shutil.copytree(upstream.path, folder.path)
    assert run_stage(folder, "lumitexels", config)["status"] == "ran"
    return folder


def _stage_bytes(folder: ObjectFolder) -> dict[str, str]:
    hashes = _hashes(folder.path / "data" / "lumitexels")
    hashes["lumitexels.usda"] = hashlib.blake2b(folder.layer("lumitexels").read_bytes()).hexdigest()
    return hashes


def test_workers_and_chunk_change_no_byte_and_no_digest(manifest, tmp_path, monkeypatch):
    """The fields marked execution-only are: any value gives the same table, layer and digest."""
    upstream = _upstream(manifest, tmp_path / "upstream")
    serial = _lumitexels(upstream, tmp_path / "serial", lumitexels.Config(density=0.5, workers=1))
    small_chunks = _lumitexels(upstream, tmp_path / "chunks", lumitexels.Config(density=0.5, workers=1, chunk=1000))
    monkeypatch.setattr(lumitexels, "PARALLEL_MIN_WORK", 0)  # a real 2-process pool on a small job
    pooled = _lumitexels(upstream, tmp_path / "pooled", lumitexels.Config(density=0.5, workers=2, chunk=97))
    reference = _stage_bytes(serial)
    assert len(reference) > 10  # the arrays, their digest marker and the layer
    assert len(np.load(serial.path / "data" / "lumitexels" / "offsets.npy")) > 10 * 97  # many chunks
    assert _stage_bytes(pooled) == reference
    assert _stage_bytes(small_chunks) == reference
    # the folder is up to date for any execution knob (a machine with another core count)
    again = run_stage(serial, "lumitexels", lumitexels.Config(density=0.5, workers=3, chunk=5000))
    assert again["status"] == "skipped"
    # ... and not for a field that changes the result
    assert run_stage(serial, "lumitexels", lumitexels.Config(density=0.4, workers=1))["status"] == "ran"

