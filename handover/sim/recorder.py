"""The `Recorder` system: named time series of a run, for `log.npz`."""

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem


class Recorder(LeafSystem):
    """Samples every named vector input at a fixed rate.

    One input port per channel, of the given size; a channel whose port is
    not connected records NaN. The samples live in this system (one run per
    instance: `clear()` before reusing it), like a lab's data logger;
    `arrays()` returns them as {"t": (T,), name: (T, size)}.

    .. pydrake_system::

        name: Recorder
        input_ports:
        - <channel 0>
        - ...

    Args:
        channels: name -> size, in port order.
        period: the sampling period [s] (0.01: 100 Hz).
    """

    def __init__(self, channels: dict[str, int], period: float = 0.01):
        super().__init__()
        if period <= 0:
            raise ValueError(f"period = {period!r}: expected > 0 s")
        self._ports = {name: self.DeclareVectorInputPort(name, size)
                       for name, size in channels.items()}
        self._sizes = dict(channels)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._record)
        self.clear()

    def clear(self):
        self._t = []
        self._samples = {name: [] for name in self._ports}

    def _record(self, context):
        self._t.append(context.get_time())
        for name, port in self._ports.items():
            self._samples[name].append(
                np.array(port.Eval(context)) if port.HasValue(context)
                else np.full(self._sizes[name], np.nan))
        return EventStatus.Succeeded()

    def arrays(self) -> dict[str, np.ndarray]:
        """{"t": (T,), channel: (T, size)} of everything recorded so far."""
        out = {"t": np.array(self._t)}
        for name, rows in self._samples.items():
            out[name] = (np.stack(rows) if rows
                         else np.zeros((0, self._sizes[name])))
        return out
