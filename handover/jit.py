"""The compiler of the inner loops: numba's `njit`, one configuration.

The plant's derivative, the rotations and the object's wrench run
thousands of times per simulated second on one state each; numpy's per-call
overhead on arrays of 3 and 4 elements made them cost ~130 µs a call where
the arithmetic takes well under one (`handover bench loop`). Each such
equation is written once, as a loop over rows compiled here, and the numpy
wrappers that the plant, the NMPC and the tests call reshape their batches
to rows.

`cache=True`: the machine code is kept in __pycache__ beside the module, so
only the first run after a change compiles (a few seconds). No `fastmath`:
IEEE arithmetic, so the results are the plain floating-point ones.
"""

import numba

#: The decorator of every compiled kernel.
kernel = numba.njit(cache=True, nogil=True)
