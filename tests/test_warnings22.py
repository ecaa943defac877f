"""Issue 22, items 12 and 13a: warnings that are invariant to the point count, grid
parity judged per entry, an unstable frozen or sampled loop named in ``tpgen design``
with the key that fixes it, and a run too long for the sample time blamed on
``control.sample_time`` when the user never set ``simulation.duration``."""

import copy

import pytest

from tpgen.errors import ConfigError
from tpgen.model.config import MAX_SAMPLES, config_from_dict, load_config


def _raw(name="dc-servo"):
    return copy.deepcopy(load_config(name).raw)


def test_a_too_fine_sample_time_names_control_sample_time():
    raw = _raw()
    raw["control"]["sample_time"] = 1e-6
    del raw["simulation"]["duration"]                 # the default 8 s run
    with pytest.raises(ConfigError) as exc:
        config_from_dict(raw)
    e = exc.value
    assert e.key == "control.sample_time"
    assert "8000000 samples" in e.message and f"({MAX_SAMPLES})" in e.message
    assert "control.sample_time >= 2e-06 s" in e.message
    assert "simulation.duration <= 4 s" in e.message
    # a duration the user did set is still the one named
    raw["simulation"]["duration"] = 8.0
    with pytest.raises(ConfigError) as exc:
        config_from_dict(raw)
    assert exc.value.key == "simulation.duration"
