"""Stage configs: options generated from the dataclasses, validation when built, presets."""
from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path

import numpy as np
import pytest

from pipeline.api import stage_configs
from pipeline.brdf.materials import FitError, MaterialFitConfig
from pipeline.configs import _literals, add_config_options, config_from_args, field_docs
from pipeline.errors import StageError
from pipeline.presets import PRESETS
from pipeline.runner import available_stages, stage_module
from pipeline.stages import asset, lumitexels
from pipeline.stages.asset import AssetError
from pipeline.stages.lumitexels import LumitexelsError


def _parse(*argv):
    parser = argparse.ArgumentParser()
    add_config_options(parser, MaterialFitConfig)
    return config_from_args(MaterialFitConfig, parser.parse_args(list(argv)))


def test_tuple_float_int_and_union_options_parse_to_their_types():
    config = _parse("--surface-levels", "8,4,2", "--surface-coarse-ridge", "0.01", "--lobe-widths", "7",
                    "--materials", "3", "--lobes", "auto", "--no-fixed-peak")
    assert config.surface_levels == (8.0, 4.0, 2.0)
    assert config.surface_coarse_ridge == (0.01,)
    assert config.lobe_widths == 7 and config.materials == 3 and config.lobes == "auto"
    assert config.fixed_peak is False


def test_defaults_stay_when_options_are_not_given():
    assert _parse() == MaterialFitConfig()


def test_a_bad_tuple_is_an_argument_error(capsys):
    with pytest.raises(SystemExit):
        _parse("--surface-levels", "8,four")
    assert "comma-separated float values" in capsys.readouterr().err


# --------------------------------------------------------------------------- help texts
@dataclasses.dataclass(frozen=True)
class _Percent:
    speed: float = 1.0
    """About 10% faster than 1 M (a bare % used to crash argparse: "%" starts a format)."""


def test_a_percent_sign_in_a_docstring_is_help_text_not_a_format():
    parser = argparse.ArgumentParser()
    add_config_options(parser, _Percent)
    assert "About 10% faster" in " ".join(parser.format_help().split())


# --------------------------------------------------------------------------- validation
def _stage_configs():
    return [(name, stage_module(name).Config) for name in available_stages()]


def test_every_stage_config_is_checked_against_its_choices():
    """A value outside a Literal's choices raises that stage's StageError naming field and choices."""
    checked = []
    for name, config_cls in _stage_configs():
        hints = typing.get_type_hints(config_cls)
        for field in dataclasses.fields(config_cls):
            if not _literals(hints[field.name]):
                continue
            with pytest.raises(StageError) as error:
                config_cls(**{field.name: "not-a-choice"})
            assert type(error.value) is not StageError  # the stage's own subclass
            text = str(error.value)
            assert text.startswith(f"{name}: {field.name} = 'not-a-choice': expected ")
            assert all(repr(choice) in text for choice in _literals(hints[field.name]))
            checked.append(f"{name}.{field.name}")
    assert {"fit.projection", "fit.lobes", "lumitexels.footprint", "asset.index_format", "capture.up_axis"} <= set(checked)


@pytest.mark.parametrize("config_cls, values, error_cls, message", [
    (MaterialFitConfig, {"tau": 0}, FitError, "fit: tau = 0: expected a number > 0"),
    (MaterialFitConfig, {"lobes": 0}, FitError, "fit: lobes = 0: expected an integer >= 1 or 'auto'"),
    (MaterialFitConfig, {"materials": "3"}, FitError, "fit: materials = '3': expected an integer >= 1 or None"),
    (MaterialFitConfig, {"surface_levels": (2.0, -1.0)}, FitError,
     "fit: surface_levels = (2.0, -1.0): expected a sequence, each a number > 0"),
    (MaterialFitConfig, {"lobe_width_delta": 1.0}, FitError, "fit: lobe_width_delta = 1.0: expected a number >= 0 and < 1"),
    (lumitexels.Config, {"density": -0.5}, LumitexelsError, "lumitexels: density = -0.5: expected a number > 0"),
    (lumitexels.Config, {"grazing_cos": 1.0}, LumitexelsError, "lumitexels: grazing_cos = 1.0: expected a number >= 0 and < 1"),
    (asset.Config, {"gutter": -1}, AssetError, "asset: gutter = -1: expected an integer >= 0"),
])
def test_ranges_and_types_are_checked_when_a_config_is_built(config_cls, values, error_cls, message):
    with pytest.raises(error_cls) as error:
        config_cls(**values)
    assert str(error.value) == message and isinstance(error.value, StageError)


@pytest.mark.parametrize("stage, values, message", [
    ("mesh", {"subdivision_scheme": "smooth"}, "mesh: subdivision_scheme = 'smooth': expected one of"),
    ("hdr", {"low": 0.5}, "hdr: low = 0.5: expected a number >= 0 and < 0.5"),
    ("meshprep", {"target_faces": -1}, "meshprep: target_faces = -1: expected an integer >= 0"),
    ("poses", {"ratio": 1.5}, "poses: ratio = 1.5: expected a number > 0 and <= 1"),
    ("lights", {"highlight_window": 0}, "lights: highlight_window = 0: expected an integer >= 1"),
])
def test_every_stage_checks_its_config_with_its_own_error(stage, values, message):
    with pytest.raises(StageError) as error:
        stage_module(stage).Config(**values)
    assert type(error.value) is not StageError and str(error.value).startswith(message)


def test_values_within_range_pass_numpy_numbers_included():
    config = MaterialFitConfig(materials=np.int64(3), tau=np.float32(0.25), lobes="auto", surface_levels=[1.0, 0.5])
    assert config.materials == 3 and lumitexels.Config(density=2, footprint=3).density == 2


def test_config_docstrings_say_what_a_field_does_not_its_measurements():
    """Measurement histories (relighting figures on the blob) live in docs/stages.md."""
    for name, config_cls in _stage_configs():
        for field, text in field_docs(config_cls).items():
            assert "blob" not in text and "relighting" not in text, f"{name}.{field}: {text}"


# --------------------------------------------------------------------------- presets
def test_every_preset_names_existing_fields_with_valid_values():
    stages = set(available_stages())
    for preset_name, preset in PRESETS.items():
        assert preset.summary and preset.stages, preset_name
        for stage, values in preset.stages.items():
            assert stage in stages, (preset_name, stage)
            names = {f.name for f in dataclasses.fields(stage_module(stage).Config)}
            assert set(values) <= names, (preset_name, stage, set(values) - names)
        configs = stage_configs(preset_name)  # builds (and so checks) every stage's config
        for stage, values in preset.stages.items():
            assert all(getattr(configs[stage], k) == v for k, v in values.items()), (preset_name, stage)


def test_presets_are_documented():
    text = (Path(__file__).resolve().parents[1] / "docs" / "presets.md").read_text()
    for preset_name, preset in PRESETS.items():
        assert f"## `{preset_name}`" in text
        for stage, values in preset.stages.items():
            for key in values:
                assert f"`{stage}.{key}" in text, (preset_name, stage, key)


def test_explicit_options_win_over_the_preset_and_a_config_is_used_as_is():
    configs = stage_configs("seed", fit={"materials": 3, "projection": "surface"}, lumitexels={"density": 0.5})
    assert configs["fit"].materials == 3 and configs["fit"].projection == "surface"
    assert configs["fit"].projection_ridge == 0.0  # the rest of the preset stays
    assert configs["lumitexels"].density == 0.5 and configs["lumitexels"].keep_saturated is False
    given = MaterialFitConfig(materials=2)
    assert stage_configs("seed", fit=given)["fit"] is given
    assert stage_configs()["fit"] == MaterialFitConfig()


@pytest.mark.parametrize("kwargs, message", [
    ({"preset": "dense"}, "unknown preset 'dense'; presets: seed, sparse, lightstage"),
    ({"fitt": {}}, "no stage 'fitt'; stages: capture"),
    ({"fit": {"material": 3}}, "fit: no option 'material'; options: materials"),
    ({"fit": lumitexels.Config()}, "fit=: expected a pipeline.brdf.materials.MaterialFitConfig"),
])
def test_unknown_presets_stages_and_fields_are_named(kwargs, message):
    with pytest.raises(ValueError) as error:
        stage_configs(**kwargs)
    assert str(error.value).startswith(message)
