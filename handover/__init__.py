"""handover: ergonomics-aware NMPC for aerial human-robot handover on Drake.

Implements Corsini et al., "Nonlinear Model Predictive Control for
Human-Robot Handover with Application to the Aerial Case", IROS 2022.
"""

__version__ = "0.1.0"


def _one_blas_thread() -> None:
    """Limits numpy's BLAS to one thread for the whole process.

    Every matrix here is small (the RTI's condensed QP is 80 x 80): BLAS
    threads only contend with the simulator, the renderer and each other.
    Measured on 2 cores with a second job running: the NMPC's RTI step 41 ms
    with OpenBLAS's 2 threads, 14 ms with one. Set HANDOVER_BLAS_THREADS to
    keep another limit (0: leave BLAS alone).
    """
    import os

    limit = int(os.environ.get("HANDOVER_BLAS_THREADS", "1"))
    if limit > 0:
        import numpy  # noqa: F401  (loads its BLAS, which the limit then finds)
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=limit, user_api="blas")


_one_blas_thread()
