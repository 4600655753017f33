"""pointcache.py: .pc2 files, their bytes laid out by hand from the format's description
(32-byte header, then little-endian float32 x, y, z sample after sample)."""

import struct

import numpy as np
import pytest
from conftest import core

FaceTissueError = core.errors.FaceTissueError


def by_hand(frames, start, rate, version=1, magic=b"POINTCACHE2\0", samples=None):
    frames = np.asarray(frames, float)
    head = struct.pack("<12siiffi", magic, version, frames.shape[1], start, rate,
                       frames.shape[0] if samples is None else samples)
    return head + frames.astype("<f4").tobytes()


def test_written_bytes_are_the_formats(tmp_path):
    pc = core.pointcache
    # 3 samples of 2 points (not square: the counts cannot be swapped unseen)
    frames = np.arange(18, dtype=float).reshape(3, 2, 3) / 4 - 1
    path = tmp_path / "a.pc2"
    pc.write_pc2(str(path), frames, 12.5, 0.5)
    data = path.read_bytes()
    assert data == by_hand(frames, 12.5, 0.5)
    assert len(data) == 32 + 18 * 4
    assert data[:12] == b"POINTCACHE2\0"
    assert struct.unpack("<iiffi", data[12:32]) == (1, 2, 12.5, 0.5, 3)
    # the default sample rate: one frame per sample
    pc.write_pc2(str(path), frames[:1], 4.0)
    assert path.read_bytes() == by_hand(frames[:1], 4.0, 1.0)
    assert struct.unpack("<f", path.read_bytes()[24:28]) == (1.0,)


def test_reading_returns_frames_start_and_rate(tmp_path):
    pc = core.pointcache
    frames = np.random.default_rng(0).normal(size=(4, 5, 3))
    path = tmp_path / "b.pc2"
    path.write_bytes(by_hand(frames, -3.0, 2.0))
    got, start, rate = pc.read_pc2(str(path))
    assert got.shape == (4, 5, 3) and got.dtype == np.float64
    np.testing.assert_array_equal(got, frames.astype(np.float32))
    assert (start, rate) == (-3.0, 2.0)
    # what it writes it reads back, float32-exactly
    pc.write_pc2(str(path), frames, 7.0)
    got, start, rate = pc.read_pc2(str(path))
    np.testing.assert_array_equal(got, frames.astype(np.float32))
    assert (start, rate) == (7.0, 1.0)
    # one sample, no points: a header alone
    path.write_bytes(by_hand(np.zeros((1, 0, 3)), 0.0, 1.0))
    assert pc.read_pc2(str(path))[0].shape == (1, 0, 3)


def test_only_frames_of_points_can_be_written(tmp_path):
    pc = core.pointcache
    path = tmp_path / "c.pc2"
    for bad in (np.zeros((4, 3)), np.zeros((2, 4, 2)), np.zeros((2, 4, 6)), np.zeros((0, 4, 3)),
                np.zeros((2, 4, 3, 1))):
        with pytest.raises(FaceTissueError, match="one or more frames"):
            pc.write_pc2(str(path), bad, 1.0)
        assert not path.exists()
    # no points is still a cache (Blender reads it): written
    pc.write_pc2(str(path), np.zeros((2, 0, 3)), 1.0)
    assert path.read_bytes() == by_hand(np.zeros((2, 0, 3)), 1.0, 1.0)


def test_what_is_not_a_point_cache_is_refused(tmp_path):
    pc = core.pointcache
    frames = np.ones((3, 2, 3))
    path = tmp_path / "d.pc2"
    cases = {"magic": by_hand(frames, 1.0, 1.0, magic=b"POINTCACHE3\0"),
             "version 0": by_hand(frames, 1.0, 1.0, version=0),
             "version 2": by_hand(frames, 1.0, 1.0, version=2),
             "truncated": by_hand(frames, 1.0, 1.0)[:-4],
             "too long": by_hand(frames, 1.0, 1.0) + b"\0" * 12,
             "one sample more": by_hand(frames, 1.0, 1.0, samples=4),
             "one sample less": by_hand(frames, 1.0, 1.0, samples=2)}
    for name, data in cases.items():
        path.write_bytes(data)
        with pytest.raises(FaceTissueError, match="not a .pc2 point cache"):
            pc.read_pc2(str(path))
        assert name
    path.write_bytes(b"POINTCACHE2\0\1\0")
    with pytest.raises(FaceTissueError, match="not a readable"):
        pc.read_pc2(str(path))
    with pytest.raises(FaceTissueError, match="not a readable"):
        pc.read_pc2(str(tmp_path / "missing.pc2"))
