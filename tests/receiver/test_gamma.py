"""One reading of a gamma (receiver.phy.gamma.parse_gamma) behind the command lines, the config file and capture.json."""

import argparse
import math

import pytest

from receiver.io.capture import CaptureError, scene_from_dict
from receiver.phy.gamma import check_gamma, parse_gamma
from receiver.service.config import ConfigError, resolve, scene_overrides
from receiver.tools.simulate import _gamma_arg

GOOD = [("srgb", "srgb"), ("sRGB", "srgb"), (" linear ", 1.0), ("2.2", 2.2), (2.2, 2.2), (1, 1.0)]
BAD = ["log", "", "-1", "0", "nan", "inf", -2.2, 0, float("nan"), float("inf"), True, None, [2.2]]


@pytest.mark.parametrize("value,expected", GOOD)
def test_accepted_spellings(value, expected):
    assert parse_gamma(value) == expected
    check_gamma(parse_gamma(value))  # what it returns is a valid gamma


@pytest.mark.parametrize("value", BAD)
def test_refused_values_name_themselves(value):
    with pytest.raises(ValueError, match="gamma must be 'srgb', 'linear' or a positive number, got"):
        parse_gamma(value)


def test_numbers_as_text_only_where_text_is_all_there_is():
    assert parse_gamma("2.2") == 2.2
    with pytest.raises(ValueError):
        parse_gamma("2.2", text_numbers=False)  # capture.json holds JSON numbers


def _capture(gamma):
    return scene_from_dict({"format": "occ-capture/1", "width": 64, "height": 64, "row_period_us": 18.904,
                            "exposure_us": 444.0, "symbol_us": 94.5, "gamma": gamma}).gamma


@pytest.mark.parametrize("text,expected", [("srgb", "srgb"), ("LINEAR", 1.0), ("2.2", 2.2)])
def test_occ_sim_the_config_file_and_capture_json_read_alike(text, expected):
    assert _gamma_arg(text) == expected
    assert scene_overrides(resolve({"gamma": text}))["gamma"] == expected
    assert _capture(expected if not isinstance(expected, str) else text) == expected


@pytest.mark.parametrize("text", ["log", "-1", "nan"])
def test_each_reader_refuses_with_its_own_error_type(text):
    with pytest.raises(argparse.ArgumentTypeError, match="gamma must be"):
        _gamma_arg(text)
    with pytest.raises(ConfigError, match="gamma must be"):
        scene_overrides(resolve({"gamma": text}))
    value = float(text) if text != "log" else text
    with pytest.raises(CaptureError, match="gamma must be"):
        _capture(value if not (isinstance(value, float) and math.isnan(value)) else "nan")
