"""Issue 22, finding 15 ("Minor"): each sub-item reproduced, through the function that
holds the fix, or the CLI where the CLI is the subject."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest

from tpgen.errors import ConfigError
from tpgen.model.config import PRESETS, config_from_dict, load_config

ROOT = Path(__file__).resolve().parents[1]


def _preset(**changes) -> dict:
    data = copy.deepcopy(PRESETS["dc-servo"])
    for dotted, value in changes.items():
        *path, key = dotted.split("__")
        t = data
        for p in path:
            t = t.setdefault(p, {})
        t[key] = value
    return data


# -- a TOML integer too large for a float names its key ---------------------------------

def test_an_integer_too_large_for_a_float_names_its_key(tmp_path):
    text = (ROOT / "examples" / "dc_servo.toml").read_text()
    big = "1" + "0" * 400
    f = tmp_path / "big.toml"
    f.write_text(re.sub(r"(?m)^J = .*$", f"J = {big}", text))
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert e.value.key == "motor.J"
    assert "401 digits" in str(e.value) and big not in str(e.value)
    # in a list, in any section, through the dict API too; negative as well
    with pytest.raises(ConfigError) as e:
        config_from_dict(_preset(tp__domain=[-(10 ** 309), 4]))
    assert e.value.key == "tp.domain"
    # the largest integer a float holds is a number like any other (then out of range)
    with pytest.raises(ConfigError) as e:
        config_from_dict(_preset(motor__J=int(1.7976931348623157e308)))
    assert e.value.key == "motor.J" and "outside the accepted range" in str(e.value)
