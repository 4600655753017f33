"""The core's second process: arrays over pipes exactly, a task of the core's own run
there, and nothing run that is not one."""

import io

import numpy as np
import pytest
from conftest import core
from shapes import wavy_sheet


def test_arrays_cross_a_pipe_exactly():
    w = core.worker
    arrays = [np.arange(12, dtype=np.int32).reshape(4, 3), np.array([0.25]),
              np.zeros((0, 3), np.float64), np.linspace(-1, 1, 7).astype(">f4")]
    buf = io.BytesIO()
    w.write_arrays(buf, *arrays)
    w.write_arrays(buf)  # none at all
    buf.seek(0)
    got = w.read_arrays(buf)
    assert len(got) == 4
    for a, b in zip(arrays, got):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    assert got[0].flags.writeable
    assert w.read_arrays(buf) == []
    with pytest.raises(EOFError):
        w.read_arrays(buf)
    whole = io.BytesIO()
    w.write_arrays(whole, *arrays)
    cut = io.BytesIO(whole.getvalue()[:-3])  # the last array's bytes cut short
    with pytest.raises(EOFError, match="inside an array"):
        w.read_arrays(cut)
    with pytest.raises(EOFError, match="inside a header"):
        w.read_arrays(io.BytesIO(b"1\n<f8 2"))
    with pytest.raises(EOFError, match="inside a header"):
        w.read_arrays(io.BytesIO(b"2"))


def test_a_task_runs_in_the_worker_as_it_runs_here():
    """The decimation's task, called by its name in a fresh process, twice in a row."""
    w = core.worker
    rng = np.random.default_rng(3)
    verts = rng.normal(size=(200, 3))
    faces = rng.integers(0, 200, size=(300, 3)).astype(np.int32)
    here = core.decimation.simplify_arrays(verts, faces, np.array([0.5]))
    worker = w.Worker(".ct.decimation:simplify_arrays", ("numpy", "fast_simplification"))
    try:
        assert worker.submit(verts, faces, np.array([0.5]))
        assert worker.submit(verts, faces, np.array([0.5]))
        for _ in range(2):
            got = worker.result()
            assert len(got) == 2
            for a, b in zip(here, got):
                np.testing.assert_array_equal(a, b)
    finally:
        worker.close()


def test_only_the_cores_own_modules_are_tasks():
    with pytest.raises(ValueError, match="'os'"):
        core.worker.serve("os:system", io.BytesIO(b""), io.BytesIO())


def test_a_worker_whose_client_went_away_ends_quietly():
    """Its results written to a pipe no one reads any more: it ends, without a traceback
    in Blender's console (the GUI session fails on one)."""

    class Gone(io.BytesIO):
        def write(self, data):
            raise BrokenPipeError

    rng = np.random.default_rng(1)
    request = io.BytesIO()
    request.write(b"D")
    core.worker.write_arrays(request, rng.normal(size=(20, 3)),
                             rng.integers(0, 20, size=(30, 3)).astype(np.int32),
                             np.array([0.5]))
    request.seek(0)
    core.worker.serve(".ct.decimation:simplify_arrays", request, Gone())


def test_closing_now_kills_a_busy_worker_at_once():
    """A result no one wants (LOCAL's second start when the first has done it): closed
    with no wait, the worker is killed and reaped, not waited for."""
    import time

    verts, faces = wavy_sheet(300)
    worker = core.decimation.DecimationWorker()
    proc = worker.proc
    assert worker.submit(verts, faces, 0.99)
    t0 = time.perf_counter()
    worker.close(wait=0)
    assert time.perf_counter() - t0 < 1.0
    assert proc.poll() is not None and worker.proc is None


def test_annotations_resolve():
    from conftest import assert_annotations_resolve

    assert_annotations_resolve(core.worker)
