"""Many small BLAS calls on one BLAS thread.

OpenBLAS wakes its threads for every call: on vectors of a few thousand numbers that
costs more than the arithmetic, and far more on a busy machine (scipy's L-BFGS-B on
150 unknowns: 4.9 ms per step with 2 threads under load, 0.28 ms with 1). The limit
holds only inside the block, so Blender and other add-ons keep their threads.
"""

from contextlib import contextmanager


@contextmanager
def one_blas_thread():
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
