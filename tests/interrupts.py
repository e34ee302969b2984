"""A test helper: a real Ctrl-C (SIGINT to this process) at a simulated time,
so that a test of an interrupt does not depend on how fast the machine runs."""

import os
import signal


class SigintAt:
    """A run's monitor that also sends this process `times` real SIGINTs, one
    after the other, at the first step at or after simulated time `t` (two:
    a user who presses Ctrl-C twice); everything else is the wrapped
    monitor's (its frame for Fig. 3, its `finish`)."""

    def __init__(self, monitor, t: float, times: int = 1):
        self._monitor, self._t, self._times = monitor, t, times
        self._sent = False

    def __call__(self, root_context):
        if not self._sent and root_context.get_time() >= self._t:
            self._sent = True
            for _ in range(self._times):
                os.kill(os.getpid(), signal.SIGINT)  # Python runs the handler next
        return self._monitor(root_context)

    def __getattr__(self, name):
        return getattr(self._monitor, name)
