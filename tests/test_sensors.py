"""The measurement model of the [sensors] table (issue 23): encoder and current ADC."""

import math

import numpy as np
import pytest

from tpgen.model.sensors import (SensorsConfig, adc_code, adc_current, encoder_angle,
                                 encoder_count, measure, parse_sensors)


def test_the_encoder_reads_the_lower_edge_of_its_cell():
    s = SensorsConfig(encoder_cpr=500, gear_ratio=2.0)       # 1000 counts per axis turn
    q = 2 * math.pi / 1000
    assert s.theta_quantum == pytest.approx(q, rel=1e-15)
    theta = np.linspace(-0.3, 0.3, 20001)
    err = theta - encoder_angle(s, encoder_count(s, theta))
    assert err.min() >= 0.0 and err.max() < q
    assert err.max() > 0.99 * q                       # the whole cell is seen
    # an edge: just below k q reads k - 1, at k q reads k
    assert encoder_count(s, [5 * q * (1 - 1e-12), 5 * q * (1 + 1e-12)]).tolist() == [4, 5]
    assert encoder_count(s, -1e-9).item() == -1


def test_the_adc_quantises_clamps_and_applies_gain_and_offset():
    s = SensorsConfig(current_full_scale=10.0, adc_bits=12)
    q = 20.0 / 4096
    i = np.linspace(-9.99, 9.99, 5001)
    back = adc_current(s, adc_code(s, i))
    assert np.max(np.abs(back - i)) <= q / 2 + 1e-12
    assert adc_code(s, [-50.0, 50.0]).tolist() == [0, 4095]     # clamped, not wrapped
    biased = SensorsConfig(current_full_scale=10.0, adc_bits=12, current_offset=0.25,
                           current_gain_error=0.02)
    got = adc_current(biased, adc_code(biased, 4.0))
    assert abs(got - (1.02 * 4.0 + 0.25)) <= q / 2


def test_noise_is_seeded_and_has_its_sigma():
    s = SensorsConfig(current_full_scale=10.0, adc_bits=16, current_noise=0.05)
    a = adc_current(s, adc_code(s, np.zeros(20000), np.random.default_rng(7)))
    b = adc_current(s, adc_code(s, np.zeros(20000), np.random.default_rng(7)))
    assert np.array_equal(a, b)
    assert np.std(a) == pytest.approx(0.05, rel=0.03)
    assert np.array_equal(adc_code(s, np.zeros(3)), [32768] * 3)   # no rng: no noise


def test_measure_follows_the_output_matrix():
    s = parse_sensors({"observer_poles": [-3000, -4000, -5000], "encoder_cpr": 2000,
                       "current_full_scale": 8.0})
    x = np.array([[0.1234, 7.0, 1.5], [-0.05, -3.0, -2.25]])
    y = measure(s, x)
    assert y.shape == (2, 2) and s.C.shape == (2, 3)
    d = x @ s.C.T - y
    assert np.all((d[:, 0] >= 0) & (d[:, 0] < s.theta_quantum))     # encoder: [0, q)
    assert np.all(np.abs(d[:, 1]) <= s.current_quantum / 2)          # ADC: ±q/2
    assert y[1, 1] == -2.25                                          # a multiple of q_i
    with pytest.raises(ValueError, match="current_full_scale is not set"):
        measure(parse_sensors({"observer_decay_rate": 100.0}), x)
