"""Exports for other renderers: the OpenPBR network (USD and .mtlx), the ARKit USDZ, and the
fallback rendered as GGX (``svbrdf evaluate --model preview``)."""
from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Usd, UsdShade, UsdUtils

from pipeline import usdio
from pipeline.cli import main
from pipeline.commands import run_demo
from pipeline.exports import openpbr, packages
from pipeline.imageio import convert_colour
from pipeline.synth import SynthConfig


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A small demo asset (synth -> run -> evaluate), and its folder."""
    root = tmp_path_factory.mktemp("exports")
    config = SynthConfig(shape="blob", shots=10, heldout=2, width=64, height=64, materials=2, subdivisions=3)
    result = run_demo(root, synth_config=config, materials=2)
    return result["asset"], root


def _pixels(path) -> np.ndarray:
    buf = oiio.ImageBuf(str(path))
    return np.asarray(buf.get_pixels(oiio.FLOAT))


def _material(stage):
    return UsdShade.Material(stage.GetPrimAtPath(usdio.material_path(usdio.asset_name(stage))))


def test_openpbr_network_reads_the_preview_maps(demo):
    asset, _ = demo
    stage = Usd.Stage.Open(str(asset))
    material = _material(stage)
    surface = material.ComputeSurfaceSource("mtlx")[0]
    assert surface.GetIdAttr().Get() == openpbr.SURFACE_NODEDEF
    preview = packages.preview_textures(stage)
    for key, (input_name, kind, nodedef) in openpbr.MAP_INPUTS.items():
        image = UsdShade.Shader(surface.GetInput(input_name).GetConnectedSources()[0][0].source.GetPrim())
        assert image.GetIdAttr().Get() == nodedef
        assert Path(image.GetInput("file").Get().resolvedPath) == preview[key]
        texcoord = UsdShade.Shader(image.GetInput("texcoord").GetConnectedSources()[0][0].source.GetPrim())
        assert texcoord.GetIdAttr().Get() == "ND_texcoord_vector2"
    # the UsdPreviewSurface network is still the universal surface output
    assert material.ComputeSurfaceSource()[0].GetIdAttr().Get() == "UsdPreviewSurface"
    assert usdio.validation_errors(stage) == []
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(str(asset))
    assert not unresolved and set(preview.values()) <= {Path(a) for a in assets}


def test_mtlx_export_validates_and_generates_glsl_osl_mdl(demo, tmp_path):
    asset, _ = demo
    assert main(["export", "mtlx", str(asset), "-o", str(tmp_path)]) == 0
    path = next(tmp_path.glob("*.mtlx"))
    import MaterialX as mx

    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(path))
    ok, message = openpbr.validate(doc)
    assert ok, message
    for image in doc.getNodes("image"):
        assert (tmp_path / image.getInputValue("file")).is_file()
    for target, marker in (("glsl", "void main"), ("osl", "shader"), ("mdl", "export material")):
        assert marker in openpbr.generate(doc, target)


def test_arkit_usdz_holds_only_png_and_the_preview_network(demo, tmp_path):
    asset, _ = demo
    assert main(["export", "usdz", str(asset), "-o", str(tmp_path)]) == 0
    package = next(tmp_path.glob("*_arkit.usdz"))
    names = zipfile.ZipFile(package).namelist()
    assert names[0].endswith(".usdc") and all(n.endswith((".usdc", ".png")) for n in names)
    assert len([n for n in names if n.endswith(".png")]) == 4
    stage = Usd.Stage.Open(str(package))
    assert usdio.validation_errors(stage) == []
    ids = {UsdShade.Shader(p).GetIdAttr().Get() for p in stage.Traverse() if p.IsA(UsdShade.Shader)}
    assert ids == {"UsdPreviewSurface", "UsdUVTexture", "UsdPrimvarReader_float2"}
    material = _material(stage).GetPrim()
    assert not [p.GetName() for p in material.GetProperties() if p.GetName().startswith("lafortune:")]
    # the colour map is sRGB-encoded 8 bits of the linear EXR; the ior map decodes with scale/bias
    source = packages.preview_textures(Usd.Stage.Open(str(asset)))
    with zipfile.ZipFile(package) as archive:
        archive.extractall(tmp_path / "unzipped")
    diffuse = _pixels(tmp_path / "unzipped" / "preview_diffuse.png")[..., :3]
    expected = np.clip(convert_colour(_pixels(source["diffuse"])[..., :3], "lin_rec709", "srgb_tx"), 0, 1)
    assert np.abs(diffuse - expected).max() <= 1.0 / 255 + 1e-6
    surface = _material(stage).ComputeSurfaceSource()[0]
    ior_texture = UsdShade.Shader(surface.GetInput("ior").GetConnectedSources()[0][0].source.GetPrim())
    scale, bias = ior_texture.GetInput("scale").Get()[0], ior_texture.GetInput("bias").Get()[0]
    decoded = _pixels(tmp_path / "unzipped" / "preview_ior.png")[..., 0] * scale + bias
    np.testing.assert_allclose(decoded, np.clip(_pixels(source["ior"])[..., 0], 1, packages.IOR_RANGE), atol=0.04)


def test_fitted_fallback_writes_its_residual_and_renders_as_ggx(demo, tmp_path):
    asset, root = demo
    folder = tmp_path / asset.parent.name  # a copy: the module's asset stays as the demo made it
    shutil.copytree(asset.parent, folder)
    assert main(["asset", str(folder), "--preview", "fitted", "--force"]) == 0
    residual = _pixels(folder / "maps" / "preview_residual.exr")[..., 0]
    assert residual.max() > 0 and np.all(residual >= 0)
    metallic = _pixels(folder / "maps" / "preview_metallic.exr")[..., 0]
    assert np.all((metallic >= 0) & (metallic <= 1))
    assert main(["evaluate", str(folder), str(root / "capture" / "heldout.json"), "-o", str(tmp_path / "ggx"),
                 "--model", "preview"]) == 0
    report = json.loads((tmp_path / "ggx" / "evaluate.json").read_text())
    assert report["model"] == "preview" and report["mean_relight_error"] < 1.0
