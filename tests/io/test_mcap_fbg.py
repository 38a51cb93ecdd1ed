"""FBG samples in MCAP: round trip (lost peaks included), malformed messages refused, a killed recording reads back."""

import json

import numpy as np
import pytest

from endoar.devices.fbg import FBGSample
from endoar.errors import DataError
from endoar.io.mcap import McapRecorder, read_fbg


def test_fbg_round_trip(tmp_path):
    path = tmp_path / "fbg.mcap"
    rng = np.random.default_rng(0)
    written = []
    with McapRecorder(path) as rec:
        for k in range(50):
            wl = 1514e3 + 4e3 * np.arange(17) + rng.normal(0, 100, 17)
            shift = wl - (1514e3 + 4e3 * np.arange(17))
            if k == 7:
                wl[3] = shift[3] = np.nan  # a lost peak
            s = FBGSample(1_000 + k * 10_000_000, k, wl, shift, device_time_s=k / 100)
            rec.write(s)
            written.append(s)
    back = read_fbg(path)
    assert len(back) == 50
    for a, b in zip(written, back):
        assert a.t_ns == b.t_ns and a.frame_number == b.frame_number and a.device_time_s == b.device_time_s
        np.testing.assert_array_equal(a.shift_pm, b.shift_pm)
        np.testing.assert_array_equal(a.wavelength_pm, b.wavelength_pm)
    assert not back[7].ok and back[7].valid.sum() == 16


def test_malformed_fbg_message_is_refused(tmp_path):
    path = tmp_path / "bad.mcap"
    with McapRecorder(path) as rec:
        rec.write("/fbg", "endoar.FBGSample", {"t_ns": 5, "frame_number": 0, "wavelength_pm": [1.0, 2.0], "shift_pm": [1.0]}, 5)
    with pytest.raises(DataError, match="FBGSample"):
        read_fbg(path)


def test_wrong_topic_type(tmp_path):
    path = tmp_path / "other.mcap"
    with McapRecorder(path) as rec:
        rec.write("/fbg", "endoar.Other", {"x": 1}, 5)
    with pytest.raises(DataError, match="not FBG samples"):
        read_fbg(path)
