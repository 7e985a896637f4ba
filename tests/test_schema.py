"""The LafortuneSVBRDFAPI schema: registered, applicable to Materials only, valid, not drifting."""
from __future__ import annotations

import filecmp
import subprocess
import sys
from pathlib import Path


import pipeline  # registers plugins/usd before pxr builds its schema registry
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdValidation, Vt

ROOT = Path(__file__).resolve().parents[1]
SCHEMA_NAME = "LafortuneSVBRDFAPI"

#: The contract other stages and readers code against: property -> value type.
EXPECTED = {
    "lafortune:lobeCount": Sdf.ValueTypeNames.Int,
    "lafortune:clusterCount": Sdf.ValueTypeNames.Int,
    "lafortune:basisCount": Sdf.ValueTypeNames.Int,
    "lafortune:indexTexture": Sdf.ValueTypeNames.Asset,
    "lafortune:emptyIndex": Sdf.ValueTypeNames.Int,
    "lafortune:weightTextures": Sdf.ValueTypeNames.AssetArray,
    "lafortune:diffuse": Sdf.ValueTypeNames.Color3fArray,
    "lafortune:cxy": Sdf.ValueTypeNames.Color3fArray,
    "lafortune:cz": Sdf.ValueTypeNames.Color3fArray,
    "lafortune:exponent": Sdf.ValueTypeNames.Color3fArray,
    "lafortune:uvPrimvar": Sdf.ValueTypeNames.Token,
    "lafortune:fit:rmsSingle": Sdf.ValueTypeNames.Double,
    "lafortune:fit:rmsClusters": Sdf.ValueTypeNames.Double,
    "lafortune:fit:rmsProjected": Sdf.ValueTypeNames.Double,
    "lafortune:fit:rmsPfa": Sdf.ValueTypeNames.Double,
    "lafortune:fit:lumitexels": Sdf.ValueTypeNames.Int,
    "lafortune:fit:samplesPerLumitexel": Sdf.ValueTypeNames.Double,
}


def test_plugin_is_the_checkout_one():
    assert pipeline.USD_PLUGIN_DIR is not None
    assert (Path(pipeline.USD_PLUGIN_DIR) / "plugInfo.json").is_file()


def test_registry_knows_the_schema_and_its_properties():
    registry = Usd.SchemaRegistry()
    definition = registry.FindAppliedAPIPrimDefinition(SCHEMA_NAME)
    assert definition is not None and definition.GetPropertyNames()
    assert set(definition.GetPropertyNames()) == set(EXPECTED)
    for name, type_name in EXPECTED.items():
        spec = definition.GetSchemaAttributeSpec(name)
        assert spec is not None, name
        assert spec.typeName == type_name, name
    assert definition.GetAttributeFallbackValue("lafortune:emptyIndex") == 65535
    assert definition.GetAttributeFallbackValue("lafortune:uvPrimvar") == "st"
    assert registry.IsAppliedAPISchema(SCHEMA_NAME)
    assert not registry.IsMultipleApplyAPISchema(SCHEMA_NAME)
    assert list(registry.GetAPISchemaCanOnlyApplyToTypeNames(SCHEMA_NAME)) == ["Material"]


def test_every_schema_property_is_documented():
    layer = Sdf.Layer.FindOrOpen(str(ROOT / "usd_schemas" / "schema.usda"))
    cls = layer.GetPrimAtPath("/" + SCHEMA_NAME)
    assert cls.documentation.strip()
    assert set(cls.properties.keys()) == set(EXPECTED)
    for prop in cls.properties:
        assert len(prop.documentation.strip()) > 20, prop.name


def test_apply_to_material_only():
    stage = Usd.Stage.CreateInMemory()
    material = UsdShade.Material.Define(stage, "/Thing/Looks/SVBRDF").GetPrim()
    assert material.ApplyAPI(SCHEMA_NAME)
    assert material.HasAPI(SCHEMA_NAME)
    assert SCHEMA_NAME in material.GetAppliedSchemas()
    # Schema properties are built in once applied: fallbacks resolve without authoring.
    assert material.GetAttribute("lafortune:emptyIndex").Get() == 65535
    assert material.GetAttribute("lafortune:diffuse").GetTypeName() == Sdf.ValueTypeNames.Color3fArray
    xform = UsdGeom.Xform.Define(stage, "/Thing/Other").GetPrim()
    can, why = xform.CanApplyAPI(SCHEMA_NAME)
    assert not can and "Material" in why


def test_committed_plugin_files_match_a_fresh_generation(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "usd_schemas" / "generate.py"), "--out", str(tmp_path)],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    for name in ("plugInfo.json", "generatedSchema.usda"):
        committed = ROOT / "plugins" / "usd" / name
        assert filecmp.cmp(tmp_path / name, committed, shallow=False), (
            f"{committed} is stale: run `.venv/bin/python usd_schemas/generate.py`")
    plug_info = (tmp_path / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in plug_info
    assert '"Type": "resource"' in plug_info


def _validation_errors(stage) -> list[str]:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) > 10  # all registered validators, not an empty list
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [f"{e.GetValidator().GetMetadata().name if e.GetValidator() else '?'}: {e.GetMessage()}"
            for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]


def test_stage_applying_the_schema_validates_with_zero_errors(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "thing.usda"))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, "/Thing").GetPrim()
    stage.SetDefaultPrim(root)
    Usd.ModelAPI(root).SetKind("component")
    UsdGeom.Scope.Define(stage, "/Thing/Looks")
    material = UsdShade.Material.Define(stage, "/Thing/Looks/SVBRDF").GetPrim()
    material.ApplyAPI(SCHEMA_NAME)
    material.GetAttribute("lafortune:lobeCount").Set(1)
    material.GetAttribute("lafortune:clusterCount").Set(1)
    material.GetAttribute("lafortune:basisCount").Set(1)
    material.GetAttribute("lafortune:diffuse").Set(Vt.Vec3fArray([Gf.Vec3f(0.1, 0.2, 0.3)]))
    material.GetAttribute("lafortune:fit:rmsSingle").Set(0.5)
    stage.Save()
    assert not (errors := _validation_errors(stage)), errors
    # The check is live: the same validators do flag a stage without its metadata.
    bare = Usd.Stage.CreateInMemory()
    UsdShade.Material.Define(bare, "/M").GetPrim().ApplyAPI(SCHEMA_NAME)
    assert _validation_errors(bare)
