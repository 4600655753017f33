"""Quadric decimation of marching-cubes chunks in a second process.

fast-simplification holds Python's lock, so a thread gives nothing: a worker process
(``worker.Worker``) decimates one chunk while this one runs marching cubes on the next.
Its results are bit-identical to decimating in this process. Anything that stops the
worker makes ``result`` give back ``None``; the caller then decimates in its own process.
"""

from __future__ import annotations

import numpy as np

from ..worker import Worker

AGG = 8  # fast-simplification's aggressiveness: twice as fast as 7 at the same error


def simplify(verts: np.ndarray, faces: np.ndarray, reduction: float):
    """One chunk, its open borders kept so the next chunk still welds onto it."""
    import fast_simplification

    v, f = fast_simplification.simplify(verts, faces, target_reduction=reduction, agg=AGG,
                                        preserve_border=True)
    return v, np.ascontiguousarray(f, dtype=np.int32)


def simplify_arrays(verts, faces, reduction):
    """The worker's task: ``simplify`` with its reduction as a one-number array."""
    return simplify(verts, faces, float(reduction[0]))


class DecimationWorker(Worker):
    """One worker process decimating chunks: ``submit`` queues one, ``result`` gives
    (verts, faces) in order, or None once the worker has died."""

    def __init__(self):
        super().__init__(".ct.decimation:simplify_arrays", ("numpy", "fast_simplification"))

    def submit(self, verts: np.ndarray, faces: np.ndarray, reduction: float) -> bool:
        return super().submit(verts, faces, np.array([reduction], np.float64))

    def result(self):
        got = super().result()
        return None if got is None else (got[0], got[1])
