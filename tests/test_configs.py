"""Command-line options generated from the stage configs' dataclasses."""
from __future__ import annotations

import argparse

import pytest

from pipeline.brdf.materials import MaterialFitConfig
from pipeline.configs import add_config_options, config_from_args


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
