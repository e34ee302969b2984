"""The `Recorder`: named time series of a run, for `log.npz`, kept in the Context."""

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder, OutputPort, TriggerType
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink


class Recorder(Diagram):
    """Samples named vector channels at a fixed rate into the Context.

    One Drake `VectorLogSink` per channel (periodic, offset 0), so the samples
    live in the Context (`VectorLogSink` keeps its log there): a cloned
    Context carries the run's log so far, and each Context its own run. A
    channel named in `nan_channels` has no input port and records NaN (a
    log has the same channels whichever are fed). `arrays(context)` returns
    {"t": (T,), name: (T, size)}.

    .. pydrake_system::

        name: Recorder
        input_ports:
        - <channel 0>
        - ...

    Args:
        channels: name -> size, in port order.
        period: the sampling period [s] (0.01: 100 Hz).
        nan_channels: names of `channels` with nothing to record: NaN.
    """

    def __init__(self, channels: dict[str, int], period: float = 0.01,
                 nan_channels=frozenset()):
        super().__init__()
        if period <= 0:
            raise ValueError(f"period = {period!r}: expected > 0 s")
        unknown = set(nan_channels) - set(channels)
        if unknown:
            raise ValueError(f"nan_channels {sorted(unknown)} are not channels "
                             f"{list(channels)}")
        builder = DiagramBuilder()
        self._sinks = {}
        for name, size in channels.items():
            sink = builder.AddNamedSystem(name, VectorLogSink(
                size, {TriggerType.kPeriodic}, period))
            if name in nan_channels:
                nan = builder.AddNamedSystem(f"{name}_nan",
                                             ConstantVectorSource(np.full(size, np.nan)))
                builder.Connect(nan.get_output_port(), sink.get_input_port())
            else:
                builder.ExportInput(sink.get_input_port(), name)
            self._sinks[name] = sink
        builder.BuildInto(self)

    def arrays(self, context) -> dict[str, np.ndarray]:
        """{"t": (T,), channel: (T, size)} of everything recorded so far in
        `context`: the root Context of the Diagram holding this recorder
        (e.g. `simulator.get_context()`), or the recorder's own if it is the root."""
        logs = {name: sink.FindLog(context) for name, sink in self._sinks.items()}
        out = {"t": next(iter(logs.values())).sample_times().copy() if logs
               else np.zeros(0)}
        for name, log in logs.items():
            out[name] = log.data().T.copy()
        return out


def AddRecorder(builder: DiagramBuilder, channels: dict[str, OutputPort | int], *,
                period: float = 0.01, name: str = "recorder") -> Recorder:
    """Adds a `Recorder` of `channels` to `builder` and connects it.

    Args:
        channels: name -> the output port to record, or the size of a channel
            with nothing to record (NaN), in log order.
        period: the sampling period [s].
        name: the recorder's system name.
    """
    sizes = {key: value if isinstance(value, int) else value.size()
             for key, value in channels.items()}
    nan = {key for key, value in channels.items() if isinstance(value, int)}
    recorder = builder.AddNamedSystem(name, Recorder(sizes, period, nan_channels=nan))
    for key, port in channels.items():
        if key not in nan:
            builder.Connect(port, recorder.GetInputPort(key))
    return recorder
