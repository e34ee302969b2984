"""A test helper: a cloned Context reproduces the next steps exactly
(STYLE.md: all of a system's state is in its Context, none in Python
attributes changed during a simulation)."""

import numpy as np
from pydrake.systems.analysis import InitializeParams, Simulator
from pydrake.systems.framework import EventStatus


def _values(root_context, ports) -> list[np.ndarray]:
    return [np.array(port.Eval(port.get_system().GetMyContextFromRoot(root_context)))
            for port in ports]


def advance(system, context, duration: float, ports=(), configure=None) -> list:
    """Advances `context` by `duration` in a new Simulator. Initialization
    events are suppressed: they ran when the context's run began.
    `configure(simulator)`, if given, sets the new Simulator up (e.g. its
    integrator) before it starts.

    Returns:
        [(t, [value of each of `ports`])] after every step: vector output
        ports of `system` or of its subsystems.
    """
    trace = []

    def monitor(root_context):
        trace.append((root_context.get_time(), _values(root_context, ports)))
        return EventStatus.DidNothing()

    simulator = Simulator(system, context)
    if configure is not None:
        configure(simulator)
    simulator.set_monitor(monitor)
    simulator.Initialize(InitializeParams(suppress_initialization_events=True))
    simulator.AdvanceTo(context.get_time() + duration)
    return trace


def state_arrays(context) -> dict[str, np.ndarray]:
    """The numeric state of a Context: continuous, and each discrete group."""
    out = {"continuous": context.get_continuous_state_vector().CopyToVector()}
    discrete = context.get_discrete_state()
    for i in range(discrete.num_groups()):
        out[f"discrete {i}"] = discrete.get_vector(i).CopyToVector()
    return out


def assert_same(test, root_a, root_b, ports=()) -> None:
    """Asserts the two root Contexts equal bit for bit: time, numeric state,
    and the values of the vector output `ports` (of any subsystem)."""
    test.assertEqual(root_a.get_time(), root_b.get_time())
    a, b = state_arrays(root_a), state_arrays(root_b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    for port, value_a, value_b in zip(ports, _values(root_a, ports), _values(root_b, ports)):
        np.testing.assert_array_equal(value_a, value_b, err_msg=port.get_name())


def assert_same_traces(test, trace_a: list, trace_b: list, ports=()) -> None:
    """Asserts two traces of `advance` equal bit for bit, step by step."""
    test.assertEqual([t for t, _ in trace_a], [t for t, _ in trace_b])
    for (t, values_a), (_, values_b) in zip(trace_a, trace_b):
        for port, value_a, value_b in zip(ports, values_a, values_b):
            np.testing.assert_array_equal(value_a, value_b,
                                          err_msg=f"{port.get_name()} at t = {t}")


def assert_clone_reproduces(test, system, context, *, t_split: float, duration: float,
                            ports=()):
    """Advances `context` to `t_split`, clones it, then advances the original
    and the clone by `duration`, each in its own new Simulator, the original
    first, and asserts that `ports` took the same values after every step and
    that the two end in the same state. Returns (original, clone).

    Both go through the same calls from the same Context, so they differ only
    if a system keeps state outside its Context (the original's run moves it
    before the clone's starts).
    """
    Simulator(system, context).AdvanceTo(t_split)
    clone = context.Clone()
    trace = advance(system, context, duration, ports)
    trace_clone = advance(system, clone, duration, ports)
    test.assertGreater(len(trace), 1)
    assert_same_traces(test, trace, trace_clone, ports)
    assert_same(test, context, clone, ports)
    return context, clone
