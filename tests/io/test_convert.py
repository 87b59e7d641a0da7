"""Conversion end to end (:mod:`evvpr.io.convert`): real recordings through `evvpr convert`, and
interrupted writes."""

from __future__ import annotations

import numpy as np
import pytest

from evvpr.cli import main
from evvpr.errors import EventFormatError, SensorSizeError
from evvpr.events import SensorSize
from evvpr.io import read
from evvpr.io.convert import convert, summarise
from evvpr.io.h5 import H5Reader

REAL = [
    ("dvxplorer_320x240.aedat4", None, SensorSize(240, 320)),
    ("prophesee_evt2_640x480.raw", "480x640", SensorSize(480, 640)),
    ("prophesee_evt3_1280x720.raw", "720x1280", SensorSize(720, 1280)),
]


@pytest.mark.parametrize("name, size, expected", REAL)
def test_real_recordings_convert_and_read_back(real_file, tmp_path, capsys, name, size, expected):
    src = real_file(name)
    dst = tmp_path / "out.h5"
    args = ["convert", str(src), str(dst)] + (["--size", size] if size else [])
    assert main(args) == 0
    summary = capsys.readouterr().out
    original = read(src, size=None if size is None else SensorSize.parse(size))
    n_off, n_on = original.events.count_by_polarity()
    assert f"events: {len(original.events):,} (on {n_on:,}, off {n_off:,})" in summary
    with H5Reader(dst) as reader:
        assert reader.size == expected
        back = reader.recording()
    for column in ("t_us", "x", "y", "p"):
        assert np.array_equal(getattr(back.events, column), getattr(original.events, column))
    if original.imu is not None:
        assert np.array_equal(back.imu.gyro_rads, original.imu.gyro_rads)


def test_raw_without_size_says_how_to_give_it(real_file, tmp_path):
    with pytest.raises(SensorSizeError, match="--size"):
        convert(real_file("prophesee_evt3_1280x720.raw"), tmp_path / "out.h5")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "name, size, keep",
    [
        ("dvxplorer_320x240.aedat4", None, lambda n: int(n * 0.6)),  # inside a packet
        ("prophesee_evt2_640x480.raw", SensorSize(480, 640), lambda n: n - 2),  # inside the last word
    ],
)
def test_truncated_recording_leaves_destination_untouched(real_file, tmp_path, name, size, keep):
    data = real_file(name).read_bytes()
    cut = tmp_path / f"cut_{name}"
    cut.write_bytes(data[: keep(len(data))])
    dst = tmp_path / "out.h5"
    dst.write_bytes(b"previous result")
    with pytest.raises(EventFormatError) as info:
        convert(cut, dst, size=size, overwrite=True)
    assert str(cut) in str(info.value)
    assert dst.read_bytes() == b"previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([cut.name, "out.h5"])


def test_summarise_reads_back_what_convert_counted(real_file, tmp_path):
    src = real_file("dvxplorer_320x240.aedat4")
    written = convert(src, tmp_path / "out.h5")
    assert written.n_events > 0 and written.duration_s > 0
    for summary in (summarise(tmp_path / "out.h5"), summarise(src)):  # from the metadata, and decoded
        assert (summary.size, summary.n_events, summary.n_on, summary.t_first_us, summary.t_last_us,
                summary.counts) == (written.size, written.n_events, written.n_on, written.t_first_us,
                                    written.t_last_us, written.counts)
    assert summarise(tmp_path / "out.h5").format == "h5" and summarise(src).format == "aedat4"
