"""The asset stage on a tiny real object: textures, the LafortuneSVBRDFAPI material, validation.

The upstream is real but small: the capture and mesh stages run on a two-quad strip (one shot),
then the test authors the lumitexel and fit layers the way those stages do (data arrays on the
pipeline prims, ``primvars:st`` on the mesh) from known values: two UV charts with a seam
between them (the quads share an edge in 3D, their charts are mirrored and apart in UV), three
clusters (two in chart A, split at y = 0.5; one in chart B), basis weights that are known
functions of the surface position, and one texel of chart A without a lumitexel.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdLux, UsdShade, UsdUtils, UsdValidation, Vt

from pipeline import conventions, textures, usdio
from pipeline.brdf import lafortune
from pipeline.imageio import write_image
from pipeline.runner import ObjectFolder, run_stage, write_asset_structure
from pipeline.stages import asset, capture

NAME = "strip"
WIDTH, HEIGHT = 40, 16
#: Texel rectangles (first/last column, first/last row) of the two charts.
CHART_A = (3, 14, 3, 12)
CHART_B = (21, 32, 3, 12)
GUTTER = 2
#: One interior texel of chart A left without a lumitexel (filled from its neighbours).
UNMEASURED = (8, 10)
BASIS_USED = (2, 1, 2)  # basis size of clusters 0, 1, 2; B = 2, slot 1 of cluster 1 unused


def _basis_params() -> np.ndarray:
    """(C=3, B=2, 3, P=4) known one-lobe BRDFs (mirror lobes), unused slot all zero."""
    rho_d = np.array([[[0.10, 0.05, 0.02], [0.02, 0.08, 0.12]],
                      [[0.15, 0.15, 0.15], [0.0, 0.0, 0.0]],
                      [[0.05, 0.02, 0.01], [0.20, 0.10, 0.05]]])
    c = np.array([[0.9, 0.95], [0.8, 0.0], [1.0, 0.85]])
    n = np.array([[20.0, 80.0], [5.0, 0.0], [300.0, 40.0]])
    cz = np.repeat(c[..., None, None], 3, axis=-1)  # (C, B, K=1, 3)
    exponent = np.repeat(n[..., None, None], 3, axis=-1)
    return lafortune.join_params(rho_d, -cz, cz, exponent)


def _chart_st(x: np.ndarray, y: np.ndarray, chart_b: np.ndarray) -> np.ndarray:
    """st of surface points: chart A maps x in [0, 1], chart B maps x in [1, 2] mirrored."""
    a_col0, a_col1, row0, row1 = CHART_A
    b_col0 = CHART_B[0]
    span_s = (a_col1 + 1 - a_col0) / WIDTH
    s = np.where(chart_b, (b_col0 + 0.0) / WIDTH + (2.0 - x) * span_s, a_col0 / WIDTH + x * span_s)
    t = 1.0 - (row1 + 1.0) / HEIGHT + y * (row1 + 1.0 - row0) / HEIGHT  # y = 0 at the chart bottom
    return np.stack([s, t], axis=-1)


def _write_capture(folder: Path) -> Path:
    """A one-shot capture of the strip: OBJ mesh, an 8x8 linear PNG, a manifest."""
    (folder / "images").mkdir(parents=True)
    vertices = "\n".join(f"v {x} {y} 0" for y in (0, 1) for x in (0, 1, 2))
    # vertices: 1 (0,0) 2 (1,0) 3 (2,0) 4 (0,1) 5 (1,1) 6 (2,1); quads A = x in [0,1], B = [1,2]
    faces = "f 1 2 5\nf 1 5 4\nf 2 3 6\nf 2 6 5"
    (folder / "mesh.obj").write_text(vertices + "\n" + faces + "\n")
    write_image(folder / "images" / "s0.png", np.full((8, 8, 3), 0.5, dtype=np.float32), "uint8")
    manifest = {"format": "svbrdf-capture/1", "name": NAME, "units": "meters", "mesh": "mesh.obj",
                "color_space": "lin_rec709", "light_intensity": [1.0, 1.0, 1.0],
                "shots": [{"image": "images/s0.png", "light": {"position": [1.0, 0.5, 3.0]},
                           "camera": {"width": 8, "height": 8, "fx": 8.0, "fy": 8.0, "cx": 4.0, "cy": 4.0,
                                      "world_to_camera": [[1, 0, 0, -1], [0, -1, 0, 0.5], [0, 0, -1, 3], [0, 0, 0, 1]]}}]}
    path = folder / "capture.json"
    path.write_text(json.dumps(manifest))
    return path


def _barycentric(points: np.ndarray, triangle: np.ndarray) -> np.ndarray:
    """Barycentric (w0, w1, w2) of 2-D ``points (n, 2)`` in ``triangle (3, 2)``."""
    a, b, c = triangle
    m = np.array([b - a, c - a]).T
    w12 = np.linalg.solve(m, (points - a).T).T
    return np.column_stack([1.0 - w12.sum(1), w12])


def _author_upstream(folder: ObjectFolder) -> dict:
    """Author the lumitexel and fit layers (+ data) from known values; returns the truth."""
    stage = folder.open_stage()
    mesh = usdio.read_mesh(stage)
    vertices, faces = mesh.vertices, mesh.faces
    centroid_x = vertices[faces].mean(axis=1)[:, 0]
    corner_b = np.repeat(centroid_x[:, None] > 1.0, 3, axis=1)
    corner_st = _chart_st(vertices[faces][..., 0], vertices[faces][..., 1], corner_b)  # (nf, 3, 2)

    cols, rows = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    centres = conventions.texel_to_st(cols.ravel(), rows.ravel(), WIDTH, HEIGHT)
    texel, face, bary = [], [], []
    for f in range(len(faces)):
        w = _barycentric(centres, corner_st[f])
        inside = np.flatnonzero((w >= -1e-9).all(axis=1))
        for i in inside:
            key = (cols.ravel()[i], rows.ravel()[i])
            if key in texel or key == UNMEASURED:
                continue
            texel.append(key)
            face.append(f)
            bary.append(w[i, 1:])
    texel = np.array(texel, dtype=np.int32)
    face = np.array(face, dtype=np.int32)
    bary = np.array(bary, dtype=np.float32)
    points = mesh_points(vertices, faces, face, bary)
    cluster = np.where(points[:, 0] > 1.0, 2, np.where(points[:, 1] > 0.5, 1, 0)).astype(np.int32)
    weights = np.stack([0.5 + 0.25 * points[:, 0], 0.25 + 0.5 * points[:, 1]], axis=1).astype(np.float32)
    weights[cluster == 1, 1] = 0.0  # cluster 1 has one basis BRDF
    params = _basis_params().astype(np.float32)

    def author(stage_name: str, arrays: dict, figures: dict, extra) -> None:
        data = folder.path / "data" / stage_name
        data.mkdir(parents=True, exist_ok=True)
        layer = Sdf.Layer.CreateNew(str(folder.layer(stage_name)))
        layer_stage = Usd.Stage.Open(layer)
        prim = usdio.define_scope(layer_stage, usdio.pipeline_path(NAME, stage_name))
        files = {}
        for key, value in arrays.items():
            np.save(data / f"{key}.npy", value)
            files[key] = f"./data/{stage_name}/{key}.npy"
        usdio.set_data_paths(prim, files)
        usdio.set_figures(prim, figures)
        extra(layer_stage, prim)
        layer.Save()

    def lumitexel_extra(layer_stage, prim):
        prim.CreateAttribute("svbrdf:textureWidth", Sdf.ValueTypeNames.Int).Set(WIDTH)
        prim.CreateAttribute("svbrdf:textureHeight", Sdf.ValueTypeNames.Int).Set(HEIGHT)
        mesh_prim = UsdGeom.Mesh(layer_stage.OverridePrim(usdio.mesh_path(NAME)))
        primvar = UsdGeom.PrimvarsAPI(mesh_prim).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
        primvar.Set(Vt.Vec2fArray.FromNumpy(corner_st.reshape(-1, 2).astype(np.float32)))
        primvar.SetIndices(Vt.IntArray.FromNumpy(np.arange(corner_st.size // 2, dtype=np.int32)))

    author("lumitexels", {"texel": texel, "face": face, "bary": bary},
           {"lumitexels": len(texel), "samples": 7 * len(texel)}, lumitexel_extra)
    figures = {"lumitexels": len(texel), "samples_per_lumitexel": 7.0, "rms_single": 0.4,
               "rms_clusters": 0.2, "rms_projected": 0.1, "rms_pfa": 0.08}
    author("fit", {"cluster": cluster, "weights": weights, "basis_params": params}, figures, lambda s, p: None)
    write_asset_structure(folder, 1.0, "Z")
    return {"texel": texel, "face": face, "bary": bary, "cluster": cluster, "weights": weights,
            "params": params, "corner_st": corner_st, "figures": figures}


def mesh_points(vertices, faces, face, bary) -> np.ndarray:
    """World points at (face, Embree bary) hits."""
    tri = vertices[faces[face]]
    b1, b2 = bary[:, :1], bary[:, 1:2]
    return (1 - b1 - b2) * tri[:, 0] + b1 * tri[:, 1] + b2 * tri[:, 2]


@pytest.fixture(scope="module")
def strip(tmp_path_factory):
    """The strip object after capture, mesh, (authored) lumitexels and fit, and the asset stage."""
    root = tmp_path_factory.mktemp("asset")
    manifest = _write_capture(root / "capture")
    folder = ObjectFolder(root / "out" / NAME)
    folder.path.mkdir(parents=True)
    run_stage(folder, "capture", capture.Config(manifest=manifest))
    run_stage(folder, "mesh")
    truth = _author_upstream(folder)
    # the closed-form preview mapping: test_preview_network_and_binding checks its values
    result = run_stage(folder, "asset", asset.Config(gutter=GUTTER, preview="mapped"))
    assert result["status"] == "ran"
    return folder, truth, result


def read_uint16(path: Path) -> np.ndarray:
    source = oiio.ImageInput.open(str(path))
    spec = source.spec()
    assert spec.nchannels == 1 and spec.format == oiio.UINT16
    pixels = source.read_image("uint16")
    source.close()
    return np.asarray(pixels).reshape(spec.height, spec.width)


def read_float(path: Path) -> np.ndarray:
    buf = oiio.ImageBuf(str(path))
    spec = buf.spec()
    return np.asarray(buf.get_pixels(oiio.FLOAT)).reshape(spec.height, spec.width, spec.nchannels)


def material_prim(folder: ObjectFolder) -> tuple[Usd.Stage, Usd.Prim]:
    """The composed object stage (kept: a prim dies with its stage) and the Material on it."""
    stage = folder.open_stage()
    return stage, stage.GetPrimAtPath(usdio.material_path(NAME))


def resolved(prim: Usd.Prim, name: str):
    value = prim.GetAttribute(name).Get()
    if isinstance(value, Sdf.AssetPath):
        return Path(value.resolvedPath)
    return [Path(v.resolvedPath) for v in value]


# --------------------------------------------------------------------------- textures
def test_index_texture_file_is_exact_uint16_with_st_orientation(tmp_path):
    """A texel at row 0 is read back at row 0 and is where st t ~ 1 looks it up."""
    index = np.full((4, 6), textures.EMPTY_INDEX, dtype=np.uint16)
    index[0, 1] = 7
    index[3, 4] = 40000
    for suffix in ("png", "tif"):
        back = read_uint16(textures.write_index(tmp_path / f"index.{suffix}", index))
        np.testing.assert_array_equal(back, index)
        st = conventions.texel_to_st([1, 4], [0, 3], 6, 4)
        assert st[0, 1] > 0.85 and st[1, 1] < 0.15
        xy = np.floor(conventions.st_to_texel(st, 6, 4)).astype(int)
        assert back[xy[0, 1], xy[0, 0]] == 7 and back[xy[1, 1], xy[1, 0]] == 40000
    with pytest.raises(ValueError):
        textures.write_index(tmp_path / "bad.png", index.astype(np.int32))


def test_stage_index_texture_matches_the_lumitexels_through_st(strip):
    folder, truth, _ = strip
    _stage, prim = material_prim(folder)
    index = read_uint16(resolved(prim, "lafortune:indexTexture"))
    assert index.shape == (HEIGHT, WIDTH)
    cols, rows = truth["texel"][:, 0], truth["texel"][:, 1]
    np.testing.assert_array_equal(index[rows, cols], truth["cluster"])
    # Look every lumitexel up the way a renderer does: st interpolated on its face, nearest texel.
    st = np.einsum("nk,nkd->nd", np.column_stack([1 - truth["bary"].sum(1), truth["bary"]]),
                   truth["corner_st"][truth["face"]])
    xy = np.floor(conventions.st_to_texel(st, WIDTH, HEIGHT)).astype(int)
    np.testing.assert_array_equal(index[xy[:, 1], xy[:, 0]], truth["cluster"])
    # Chart A's top rows (small row numbers, st t near 1) are cluster 1 (y > 0.5), bottom rows 0.
    assert index[CHART_A[2], CHART_A[0]] == 1 and index[CHART_A[3], CHART_A[0]] == 0
    # The unmeasured texel took its neighbours' cluster; texels far from the charts are empty.
    assert index[UNMEASURED[1], UNMEASURED[0]] == index[UNMEASURED[1], UNMEASURED[0] - 1]
    assert index[0, 0] == textures.EMPTY_INDEX and index[HEIGHT - 1, 18] == textures.EMPTY_INDEX
    assert prim.GetAttribute("lafortune:emptyIndex").Get() == textures.EMPTY_INDEX == 65535


def test_weight_textures_are_zero_outside_their_cluster(strip):
    folder, truth, _ = strip
    _stage, prim = material_prim(folder)
    index = read_uint16(resolved(prim, "lafortune:indexTexture"))
    paths = resolved(prim, "lafortune:weightTextures")
    assert len(paths) == 3 and all(p.suffix == ".exr" for p in paths)
    surface = textures.chart_coverage(truth["corner_st"], WIDTH, HEIGHT)
    cols, rows = truth["texel"][:, 0], truth["texel"][:, 1]
    for c, path in enumerate(paths):
        weights = read_float(path)
        assert weights.shape == (HEIGHT, WIDTH, 2)
        assert np.all(weights[index != c] == 0.0)  # a partition: gutter texels too
        assert np.all(weights[index == textures.EMPTY_INDEX] == 0.0)
        mine = truth["cluster"] == c
        np.testing.assert_array_equal(weights[rows[mine], cols[mine]], truth["weights"][mine])
        assert np.all(weights[surface & (index == c)][:, 0] > 0)
    assert np.all(read_float(paths[1])[..., 1] == 0.0)  # the unused basis slot of cluster 1


def test_gutter_fills_each_side_of_the_seam_from_its_own_chart(strip):
    folder, truth, _ = strip
    _stage, prim = material_prim(folder)
    index = read_uint16(resolved(prim, "lafortune:indexTexture"))
    weights = [read_float(p) for p in resolved(prim, "lafortune:weightTextures")]
    a_last, b_first = CHART_A[1], CHART_B[0]
    rows = np.arange(CHART_A[2], CHART_A[3] + 1)
    for k in range(1, GUTTER + 1):
        np.testing.assert_array_equal(index[rows, a_last + k], index[rows, a_last])
        np.testing.assert_array_equal(index[rows, b_first - k], 2)
        np.testing.assert_array_equal(weights[2][rows, b_first - k], weights[2][rows, b_first])
        for c in (0, 1):
            # Each weight texture extends its own cluster: along a row whose border texel is of
            # cluster c, that texel is the unique nearest cluster-c texel of the gutter texels.
            mine = rows[index[rows, a_last] == c]
            assert mine.size >= 3
            np.testing.assert_array_equal(weights[c][mine, a_last + k], weights[c][mine, a_last])
            assert np.all(weights[c][rows, b_first - k] == 0.0)
    # Beyond the gutter width the seam gap stays empty.
    gap = np.arange(a_last + GUTTER + 1, b_first - GUTTER)
    assert gap.size and np.all(index[:, gap] == textures.EMPTY_INDEX)
    # A bilinear lookup on chart B's border edge (the seam) sees chart B's weights, not black.
    st = np.array([[b_first / WIDTH, conventions.texel_to_st([b_first], [6], WIDTH, HEIGHT)[0, 1]]])
    xy = conventions.st_to_texel(st, WIDTH, HEIGHT)[0] - 0.5
    x0, fx = int(np.floor(xy[0])), xy[0] - np.floor(xy[0])
    row = int(round(xy[1]))
    bilinear = (1 - fx) * weights[2][row, x0] + fx * weights[2][row, x0 + 1]
    np.testing.assert_allclose(bilinear, weights[2][row, b_first], rtol=1e-6)


def test_gutter_helpers_on_a_small_image():
    surface = np.zeros((5, 9), dtype=bool)
    surface[1:4, 1:3] = True  # chart 1
    surface[1:4, 6:8] = True  # chart 2, three texels apart
    values = np.where(surface, np.where(np.arange(9) < 4, 1.0, 2.0)[None, :], 0.0)
    gutter = textures.gutter_mask(surface, 1)
    filled = textures.fill_nearest(values, surface, gutter, 1)
    assert filled[2, 3] == 1.0 and filled[2, 5] == 2.0 and filled[2, 4] == 0.0
    assert filled[0, 1] == 1.0 and filled[4, 7] == 2.0
    np.testing.assert_array_equal(filled[surface], values[surface])
    assert not gutter[surface].any() and gutter.sum() == int((filled[~surface] != 0).sum())


# --------------------------------------------------------------------------- the material
def test_schema_attributes_have_documented_lengths_and_order(strip):
    folder, truth, result = strip
    _stage, prim = material_prim(folder)
    assert prim.IsA(UsdShade.Material) and prim.HasAPI("LafortuneSVBRDFAPI")
    get = lambda name: prim.GetAttribute(f"lafortune:{name}").Get()
    clusters, bases, lobes = 3, 2, 1
    assert (get("clusterCount"), get("basisCount"), get("lobeCount")) == (clusters, bases, lobes)
    params = truth["params"]
    rho_d, cxy, cz, n = lafortune.split_params(params)
    diffuse = np.array(get("diffuse"))
    assert diffuse.shape == (clusters * bases, 3)
    for name, values in (("cxy", cxy), ("cz", cz), ("exponent", n)):
        assert np.array(get(name)).shape == (clusters * bases * lobes, 3)
    for c in range(clusters):
        for b in range(bases):
            np.testing.assert_array_equal(diffuse[c * bases + b], rho_d[c, b])
            for i in range(lobes):
                np.testing.assert_array_equal(np.array(get("exponent"))[(c * bases + b) * lobes + i], n[c, b, i])
                np.testing.assert_array_equal(np.array(get("cxy"))[(c * bases + b) * lobes + i], cxy[c, b, i])
    assert not np.any(diffuse[1 * bases + 1]) and not np.any(np.array(get("exponent"))[(1 * bases + 1) * lobes])
    assert get("uvPrimvar") == "st"
    figures = truth["figures"]
    assert get("fit:rmsSingle") == figures["rms_single"] and get("fit:rmsPfa") == figures["rms_pfa"]
    assert get("fit:lumitexels") == len(truth["texel"]) and get("fit:samplesPerLumitexel") == 7.0
    assert result["figures"]["filled_texels"] == 1  # the unmeasured texel


def test_reader_of_the_schema_gets_back_the_fitted_brdf(strip):
    """The renderer's asset reader (``pipeline.render.asset``) sees exactly the fitted SVBRDF."""
    from pipeline.render.asset import load_asset

    folder, truth, _ = strip
    loaded = load_asset(folder.interface)
    np.testing.assert_array_equal(loaded.params, truth["params"].astype(np.float64))
    st = np.einsum("nk,nkd->nd", np.column_stack([1 - truth["bary"].sum(1), truth["bary"]]),
                   truth["corner_st"][truth["face"]])
    cluster, weights = loaded.lookup(st)
    np.testing.assert_array_equal(cluster, truth["cluster"])
    np.testing.assert_allclose(weights, truth["weights"], rtol=1e-6)


def test_preview_network_and_binding(strip):
    folder, truth, _ = strip
    stage = folder.open_stage()
    material = UsdShade.Material(stage.GetPrimAtPath(usdio.material_path(NAME)))
    mesh = stage.GetPrimAtPath(usdio.mesh_path(NAME))
    bound, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
    assert bound.GetPath() == material.GetPath()
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetIdAttr().Get() == "UsdPreviewSurface"
    assert surface.GetInput("useSpecularWorkflow").Get() == 0
    sources = {}
    for name in ("diffuseColor", "metallic", "roughness", "ior"):
        texture = surface.GetInput(name).GetConnectedSources()[0][0].source
        shader = UsdShade.Shader(texture.GetPrim())
        assert shader.GetIdAttr().Get() == "UsdUVTexture"
        assert shader.GetInput("sourceColorSpace").Get() == "raw"
        reader = UsdShade.Shader(shader.GetInput("st").GetConnectedSources()[0][0].source.GetPrim())
        assert reader.GetIdAttr().Get() == "UsdPrimvarReader_float2" and reader.GetInput("varname").Get() == "st"
        sources[name] = read_float(Path(shader.GetInput("file").Get().resolvedPath))
    # The strip's materials are dielectrics (their lobes are a fraction of their albedo): metallic
    # 0, and the diffuse colour of each measured texel is pi sum_b w_b rho_d(c, b) / (1 - F0)
    # (half floats; F0 from the ior map).
    cols, rows = truth["texel"][:, 0], truth["texel"][:, 1]
    np.testing.assert_array_equal(sources["metallic"][rows, cols, 0], 0.0)
    ior = sources["ior"][rows, cols, 0].astype(np.float64)
    f0 = ((ior - 1) / (ior + 1)) ** 2
    rho_d = lafortune.split_params(truth["params"].astype(np.float64))[0]
    expected = np.pi * np.einsum("nb,nbk->nk", truth["weights"], rho_d[truth["cluster"]])
    np.testing.assert_allclose(sources["diffuseColor"][rows, cols] * (1 - f0[:, None]), expected, rtol=3e-3, atol=1e-4)
    # Cluster 2 texels are mostly its sharp basis 0 (n = 300): smoother than cluster 1 (n = 5).
    rough = sources["roughness"][rows, cols, 0]
    assert rough[truth["cluster"] == 2].max() < rough[truth["cluster"] == 1].min()
    assert np.all(sources["ior"][rows, cols, 0] > 1.0)


def _validation_errors(stage) -> list[str]:
    """All registered validators' errors (the OpenPBR nodes registered with Sdr first)."""
    assert len(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()) > 10
    return usdio.validation_errors(stage)


def test_published_asset_validates_and_lists_every_map(strip):
    folder, _, _ = strip
    stage = Usd.Stage.Open(str(folder.interface))
    assert not (errors := _validation_errors(stage)), errors
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(Sdf.AssetPath(str(folder.interface)))
    listed = {Path(a).resolve() for a in assets}
    maps = {p.resolve() for p in (folder.path / "maps").iterdir() if p.suffix in (".png", ".exr")}
    assert len(maps) == 1 + 3 + 4  # index, 3 weight maps, 4 preview maps
    assert maps <= listed, sorted(maps - listed)
    assert not [u for u in unresolved if "maps" in u]


# --------------------------------------------------------------------------- options, mapping
def test_tiled_copies_and_usdz_package(strip):
    folder, _, _ = strip
    result = run_stage(folder, "asset", asset.Config(gutter=GUTTER, tiled_copies=True, usdz=True))
    assert result["status"] == "ran"
    maps = folder.path / "maps"
    index_tx = oiio.ImageInput.open(str(maps / "index.tx"))
    assert index_tx.spec().tile_width > 0 and not index_tx.seek_subimage(0, 1)  # tiled, no mip levels
    index_tx.close()
    np.testing.assert_array_equal(read_uint16(maps / "index.tx"), read_uint16(maps / "index.png"))
    weights_tx = oiio.ImageInput.open(str(maps / "weights_00.tx"))
    assert weights_tx.seek_subimage(0, 1)  # has a mip level
    weights_tx.close()
    package = maps / f"{NAME}.usdz"
    with zipfile.ZipFile(package) as zipped:  # a usdz is an uncompressed zip
        names = set(zipped.namelist())
    assert f"{NAME}.usdc" in names and "index.png" in names and "weights_02.exr" in names
    stage = Usd.Stage.Open(str(package))
    assert stage.GetPrimAtPath(usdio.material_path(NAME)).HasAPI("LafortuneSVBRDFAPI")
    assert not stage.GetPrimAtPath(usdio.rig_path(NAME))
    # Like the interface (tests/stages/test_rig.py), the package lights and films nothing.
    prims = list(Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)))
    assert not [p.GetPath() for p in prims if p.IsA(UsdGeom.Camera) or p.HasAPI(UsdLux.LightAPI)]
    assert not (errors := _validation_errors(stage)), errors
    run_stage(folder, "asset", asset.Config(gutter=GUTTER))  # back to the module's default state


def test_roughness_mapping_matches_the_lobe_half_width():
    """GGX with alpha = roughness^2 has the Lafortune lobe's half-maximum angle (normal incidence)."""
    for n in (2.0, 10.0, 100.0, 1000.0):
        roughness = float(textures.lafortune_to_roughness(n))
        alpha2 = roughness ** 4
        view = np.linspace(0.0, 1.2, 200001)  # angle of the view from the mirror direction (= normal)
        half = view / 2.0
        ggx = alpha2 ** 2 / (np.cos(half) ** 4 * (alpha2 + np.tan(half) ** 2) ** 2)
        lafortune_lobe = np.cos(view) ** n
        assert view[np.argmax(ggx < 0.5)] == pytest.approx(view[np.argmax(lafortune_lobe < 0.5)], rel=1e-3)
    assert float(textures.lafortune_to_roughness(1e4)) == pytest.approx(0.956 * 1e4 ** -0.25, rel=0.01)
    assert np.all(np.diff(textures.lafortune_to_roughness(np.array([1.0, 5, 50, 500]))) < 0)


def test_preview_colour_is_the_albedo_of_a_dielectric_and_the_lobe_of_a_metal():
    """A plastic keeps pi rho_d / (1 - F0) as its colour and its lobe in ior; a gold-like texel
    (lobe 97 % of its albedo) becomes metallic, coloured by its lobe albedo; the ramp between is
    linear."""
    n = 88.0
    lobe_albedo = np.array([0.887, 0.647, 0.313])
    cz = (lobe_albedo * (n + 2) / (2 * np.pi)) ** (1 / n)
    plastic = lafortune.join_params(np.array([0.145, 0.026, 0.019]), np.full((1, 3), -0.9946),
                                    np.full((1, 3), 0.9946), np.full((1, 3), 40.5))
    gold = lafortune.join_params(np.array([0.0096, 0.0064, 0.0032]), -cz[None], cz[None], np.full((1, 3), n))
    basis = np.stack([plastic, gold])[:, None]  # (C=2, B=1, 3, P)
    cluster = np.array([[0, 1]])
    values = textures.preview_values(basis, cluster, np.ones((1, 2, 1)), np.ones((1, 2), bool))
    assert values["metallic"][0].tolist() == [0.0, 1.0]
    plastic_f0 = float(textures.lobe_albedo(np.full(3, 0.9946), np.full(3, 40.5)) @ textures.LUMINANCE)
    assert values["f0"][0, 0] == pytest.approx(plastic_f0, rel=1e-5)
    # The dielectric's colour makes up for the (1 - F0) the preview's layering takes off the diffuse.
    np.testing.assert_allclose(values["diffuse"][0, 0] * (1 - plastic_f0), np.pi * np.array([0.145, 0.026, 0.019]),
                               rtol=1e-5)
    np.testing.assert_allclose(values["diffuse"][0, 1], lobe_albedo, rtol=1e-5)
    assert values["roughness"][0, 1] == pytest.approx(float(textures.lafortune_to_roughness(n)), rel=1e-6)
    ramp = textures.metalness(np.array([0.8, 0.9, 0.99]), np.array([0.2, 0.1, 0.01]))
    np.testing.assert_allclose(ramp, [0.0, 0.5, 1.0], atol=1e-12)


def test_fitted_preview_in_chunks_is_the_fit_of_every_texel_at_once(monkeypatch):
    """The GGX fallback is fitted in chunks of texels (bounded memory): the same maps as one
    call on every surface texel, whatever the chunk size."""
    rng = np.random.default_rng(5)
    n = 1.0 + 60.0 * rng.random((2, 2, 1, 3))
    cz = np.full((2, 2, 1, 3), 0.97)
    basis = lafortune.join_params(0.3 * rng.random((2, 2, 3)), -cz, cz, n)  # (C=2, B=2, 3, P)
    cluster = rng.integers(0, 2, (9, 11))
    weights = rng.random((9, 11, 2)).astype(np.float32)
    surface = rng.random((9, 11)) < 0.7
    whole = textures.fitted_preview_values(basis, cluster, weights, surface)
    monkeypatch.setattr(textures, "PREVIEW_FIT_CHUNK", 5)  # not a divisor of the texel count
    chunked = textures.fitted_preview_values(basis, cluster, weights, surface)
    assert whole.keys() == chunked.keys()
    for key in whole:
        np.testing.assert_array_equal(chunked[key], whole[key])
    assert whole["residual"][surface].max() > 0 and (whole["residual"][~surface] == 0).all()


def test_lobe_albedo_is_the_normal_incidence_integral():
    cz, n = 0.95, 30.0
    theta = np.linspace(0, np.pi / 2, 20001)
    integral = np.trapezoid((cz * np.cos(theta)) ** n * np.cos(theta) * 2 * np.pi * np.sin(theta), theta)
    assert float(textures.lobe_albedo(cz, n)) == pytest.approx(integral, rel=1e-4)
    f0 = 0.04
    ior = float(textures.f0_to_ior(f0))
    assert ior == pytest.approx(1.5, rel=1e-9) and ((ior - 1) / (ior + 1)) ** 2 == pytest.approx(f0)


def test_preview_reader_sees_the_preview_maps_through_st(strip):
    """``load_preview`` (the GGX renderer path) reads each UsdPreviewSurface input's texture at
    the texel a point's st falls in, with the USD orientation (st (0, 0) = lower-left)."""
    from pipeline.render.asset import load_preview

    folder, truth, _ = strip
    preview = load_preview(folder.interface)
    stage = folder.open_stage()
    surface = UsdShade.Material(stage.GetPrimAtPath(usdio.material_path(NAME))).ComputeSurfaceSource()[0]
    cols, rows = truth["texel"][:, 0], truth["texel"][:, 1]
    st = np.column_stack([(cols + 0.5) / WIDTH, 1.0 - (rows + 0.5) / HEIGHT])
    values = preview.values(st)
    for name in ("diffuseColor", "metallic", "roughness", "ior"):
        texture = surface.GetInput(name).GetConnectedSources()[0][0].source
        pixels = read_float(Path(UsdShade.Shader(texture.GetPrim()).GetInput("file").Get().resolvedPath))
        np.testing.assert_allclose(values[name], pixels[rows, cols, :values[name].shape[1]], rtol=1e-6)


def test_nearest_known_texel_is_as_near_as_the_distance_transform_says():
    """The KD-tree over the known set's border finds, for every texel to fill, a known texel at
    the Euclidean distance the full distance transform gives; ``max_distance`` is inclusive."""
    from scipy import ndimage

    rng = np.random.default_rng(3)
    known = ndimage.binary_dilation(rng.random((120, 90)) < 0.01, iterations=3)
    target = ~known
    rows, cols, source_rows, source_cols = textures.nearest_known(known, target)
    assert len(rows) == target.sum() and known[source_rows, source_cols].all()
    expected = ndimage.distance_transform_edt(~known)[rows, cols]
    np.testing.assert_allclose(np.hypot(rows - source_rows, cols - source_cols), expected, rtol=1e-12)
    near = textures.nearest_known(known, target, 2.0)[0]
    assert len(near) == np.sum(target & (ndimage.distance_transform_edt(~known) <= 2.0))
