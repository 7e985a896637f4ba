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
from pipeline.exports import openpbr, packages
from pipeline.imageio import convert_colour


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
    ior = _pixels(source["ior"])[..., 0]
    assert bias == 1.0 and scale == pytest.approx(ior.max() - 1.0, rel=1e-3)
    np.testing.assert_allclose(decoded, ior, atol=0.51 * scale / 255)  # half an 8-bit step


def test_fitted_fallback_writes_its_residual_and_renders_as_ggx(demo, tmp_path):
    """The default fallback is fitted (with its residual map); ``--preview mapped`` brings back
    the closed-form maps, and the residual map goes with the fit. Both render as GGX."""
    asset, root = demo
    maps = asset.parent / "maps"
    residual = _pixels(maps / "preview_residual.exr")[..., 0]
    assert residual.max() > 0 and np.all(residual >= 0)
    metallic = _pixels(maps / "preview_metallic.exr")[..., 0]
    assert np.all((metallic >= 0) & (metallic <= 1))
    held_out = str(root / "capture" / "heldout.json")
    assert main(["evaluate", str(asset), held_out, "-o", str(tmp_path / "fitted"), "--model", "preview"]) == 0
    folder = tmp_path / asset.parent.name  # a copy: the module's asset stays as the demo made it
    shutil.copytree(asset.parent, folder)
    assert main(["asset", str(folder), "--preview", "mapped", "--force"]) == 0
    assert not (folder / "maps" / "preview_residual.exr").exists()
    assert main(["evaluate", str(folder), held_out, "-o", str(tmp_path / "mapped"), "--model", "preview"]) == 0
    for name in ("fitted", "mapped"):
        report = json.loads((tmp_path / name / "evaluate.json").read_text())
        assert report["model"] == "preview" and report["mean_relight_error"] < 1.0
        print(f"demo fallback as GGX, {name}: {report['mean_relight_error']:.3f}")


def test_gltf_carries_the_fallback_with_its_extensions(demo, tmp_path):
    """The .glb reads back with pygltflib: mesh in glTF's frame (+Y up), uv flipped to glTF's
    upper-left origin, the three PNG textures and both material extensions."""
    import pygltflib

    from pipeline.exports import gltf as gltf_export
    from pipeline.render.asset import load_preview

    asset, _ = demo
    assert main(["export", "gltf", str(asset), "-o", str(tmp_path)]) == 0
    document = pygltflib.GLTF2().load(str(next(tmp_path.glob("*.glb"))))
    assert set(document.extensionsUsed) == set(gltf_export.EXTENSIONS)
    material = document.materials[0]
    specular = material.extensions["KHR_materials_specular"]
    assert material.extensions["KHR_materials_ior"]["ior"] == 1.5 and specular["specularColorFactor"][0] > 0
    assert len(document.images) == 3 and all(i.mimeType == "image/png" for i in document.images)
    blob = document.binary_blob()

    def accessor(index, dtype, width):
        acc = document.accessors[index]
        view = document.bufferViews[acc.bufferView]
        data = np.frombuffer(blob, dtype, acc.count * width, view.byteOffset + (acc.byteOffset or 0))
        return data.reshape(acc.count, width) if width > 1 else data

    primitive = document.meshes[0].primitives[0]
    positions = accessor(primitive.attributes.POSITION, np.float32, 3)
    uvs = accessor(primitive.attributes.TEXCOORD_0, np.float32, 2)
    faces = accessor(primitive.indices, np.uint32, 1).reshape(-1, 3)
    preview = load_preview(str(asset))
    assert len(faces) == len(preview.faces)
    # the first corner of every triangle: Z-up (x, y, z) -> glTF (x, z, -y); st -> (s, 1 - t)
    np.testing.assert_allclose(positions[faces[:, 0]], preview.vertices[preview.faces[:, 0]][:, [0, 2, 1]] * [1, 1, -1],
                               atol=1e-6)
    np.testing.assert_allclose(uvs[faces[:, 0]], preview.corner_st[:, 0] * [1, -1] + [0, 1], atol=1e-6)
    # the F0 a glTF viewer computes, 0.04 x factor x decoded specular colour, is the asset's
    png = blob[document.bufferViews[document.images[2].bufferView].byteOffset:][:document.bufferViews[document.images[2].bufferView].byteLength]
    (tmp_path / "specular.png").write_bytes(png)
    encoded = _pixels(tmp_path / "specular.png")[..., 0]
    decoded = convert_colour(np.repeat(encoded[..., None], 3, -1), "srgb_tx", "lin_rec709")[..., 0]
    f0 = ((preview.inputs["ior"][..., 0] - 1) / (preview.inputs["ior"][..., 0] + 1)) ** 2
    np.testing.assert_allclose(0.04 * specular["specularColorFactor"][0] * decoded, f0, rtol=0.05, atol=2e-3)


@pytest.mark.parametrize("fmt", ["usd", "mitsuba", "mtlx", "usdz", "gltf"])
def test_export_of_a_missing_asset_is_one_error_and_writes_nothing(fmt, tmp_path, capsys):
    code = main(["export", fmt, str(tmp_path / "nothing.usda"), "-o", str(tmp_path / "out")])
    assert code != 0
    err = capsys.readouterr().err
    assert "nothing.usda" in err and "not found" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("fmt", ["usd", "mitsuba", "mtlx", "usdz", "gltf"])
def test_export_of_an_asset_missing_a_map_names_it_and_writes_nothing(fmt, demo, tmp_path, capsys):
    asset, _ = demo
    folder = tmp_path / asset.parent.name
    shutil.copytree(asset.parent, folder)
    (folder / "maps" / "preview_roughness.exr").unlink()
    code = main(["export", fmt, str(folder), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code != 0 and "preview_roughness.exr" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
