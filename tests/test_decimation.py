"""The decimation worker: a second process decimates marching-cubes chunks while the
import goes on. Its results are bit-identical to decimating here; a worker that dies or
cannot start costs nothing but the time."""

import os

import numpy as np
import pytest
from conftest import core
from shapes import wavy_sheet


def _border(faces):
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    return uniq[counts == 1]


def test_the_worker_gives_exactly_what_decimating_here_gives():
    d = core.decimation
    sheets = [wavy_sheet(40, 0), wavy_sheet(30, 1)]
    here = [d.simplify(v, f, 0.75) for v, f in sheets]
    worker = d.DecimationWorker()
    try:
        assert worker.alive
        for v, f in sheets:
            assert worker.submit(v, f, 0.75)
        assert worker.waiting == 2
        for (hv, hf), (v, f) in zip(here, sheets):
            wv, wf = worker.result()
            np.testing.assert_array_equal(wv, hv)
            np.testing.assert_array_equal(wf, hf)
            assert wf.dtype == np.int32 and len(wf) < 0.3 * len(f)
            # the open border is kept exactly, so the next chunk still welds onto it
            b0, b1 = _border(f), _border(wf)
            np.testing.assert_array_equal(np.sort(np.unique(v[b0].round(9), axis=0), 0),
                                          np.sort(np.unique(wv[b1].round(9), axis=0), 0))
        assert worker.waiting == 0
        with pytest.raises(RuntimeError):
            worker.result()
    finally:
        worker.close()
    assert not worker.alive and worker.proc is None


def test_a_dead_worker_gives_none_and_takes_no_more():
    d = core.decimation
    v, f = wavy_sheet(20)
    worker = d.DecimationWorker()
    proc = worker.proc
    assert worker.submit(v, f, 0.5)
    proc.kill()
    proc.wait()
    assert worker.result() is None
    assert not worker.alive
    assert not worker.submit(v, f, 0.5)
    worker.close()  # twice is fine


def test_closing_with_a_chunk_in_hand_ends_the_process():
    d = core.decimation
    v, f = wavy_sheet(120)
    worker = d.DecimationWorker()
    proc = worker.proc
    worker.submit(v, f, 0.9)
    worker.close()
    assert proc.poll() is not None
    with pytest.raises(ProcessLookupError):
        os.kill(proc.pid, 0)  # reaped: no zombie left behind


def _chunks(worker):
    s = core.surfaces
    # keep 4 x 100 / 10,000 = 4% of each chunk
    return s._Chunks(np.diag([1e-3, 1e-3, 1e-3, 1.0]), 100, 10_000, np.zeros(3), worker)


@pytest.mark.parametrize("kill_after", [None, 0, 1])
def test_chunks_decimated_by_the_worker_or_here_are_identical(kill_after):
    d = core.decimation
    sheets = [wavy_sheet(30, k) for k in range(4)]

    held = []

    def feed(chunks, kill=None):
        for k, (v, f) in enumerate(sheets):
            chunks.add(v.astype(np.float32) + [0, 0, 40 * k], f, 40 * k)
            chunks.flush()
            held.append(sum(len(x) == 3 for x in chunks.done))
            if kill == k:
                chunks.worker.proc.kill()
        return chunks.merged()

    want = feed(_chunks(None))
    worker = d.DecimationWorker()
    try:
        chunks = _chunks(worker)
        held.clear()
        got = feed(chunks, kill_after)
        # never more than two full-resolution chunks wait on the worker
        assert max(held) <= 2 and (kill_after is not None or max(held) >= 1)
    finally:
        worker.close()
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert len(want[1]) < 0.1 * sum(len(f) for _, f in sheets)


def test_the_import_with_its_worker_equals_the_import_without():
    ct = core.ct_import
    small = core.progress.run(core.phantom.HeadPhantom(spacing=(3.0, 2.0, 2.0)).volume())
    two = [core.progress.run(ct.surfaces_from_volume(small, target_faces=3000, parallel=p))
           for p in (True, False)]
    for a, b in zip(*two):
        assert a.stats["marching_cubes_triangles"] > 10 * 3000  # the chunks were decimated
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        assert 2900 <= len(a.faces) <= 3000


def test_a_process_that_is_not_the_worker_is_never_sent_a_chunk(monkeypatch, tmp_path):
    """An embedding whose executable runs something else (a Blender whose sys.executable
    is Blender): it never says hello, so no chunk is written to it (it would never read
    one) and the import decimates here."""
    d = core.decimation
    fake = tmp_path / "python-fake"
    fake.write_text("#!/bin/sh\nexec sleep 30\n")
    fake.chmod(0o755)
    monkeypatch.setattr(core.worker.sys, "executable", str(fake))
    monkeypatch.setattr(core.worker, "HELLO_WAIT", 0.5)
    worker = d.DecimationWorker()
    assert worker.alive
    v, f = wavy_sheet(10)
    assert not worker.submit(v, f, 0.5)
    assert not worker.alive and worker.proc is None
    monkeypatch.setattr(core.worker.sys, "executable", "/usr/bin/blender")
    assert d.DecimationWorker().proc is None  # not a Python: not even started


def test_annotations_resolve():
    from conftest import assert_annotations_resolve

    assert_annotations_resolve(core.decimation)


def test_a_chunk_is_decimated_at_aggressiveness_8_with_its_border_kept():
    """agg 8 halves the time of fast-simplification's default 7 at the same error
    (measured on head CTs); the border is kept so the next chunk welds on."""
    import fast_simplification

    v, f = wavy_sheet(40, 0)
    want_v, want_f = fast_simplification.simplify(v, f, target_reduction=0.75, agg=8,
                                                  preserve_border=True)
    got_v, got_f = core.decimation.simplify(v, f, 0.75)
    np.testing.assert_array_equal(got_v, want_v)
    np.testing.assert_array_equal(got_f, want_f)
    assert got_f.dtype == np.int32 and got_f.flags.c_contiguous
