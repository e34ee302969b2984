"""A test helper: a cloned Context reproduces the next steps exactly
(STYLE.md: all of a system's state is in its Context, none in Python
attributes changed during a simulation)."""

import numpy as np
from pydrake.systems.analysis import InitializeParams, Simulator


def advance(system, context, duration: float) -> None:
    """Advances `context` by `duration` in a new Simulator. Initialization
    events are suppressed: they ran when the context's run began."""
    simulator = Simulator(system, context)
    simulator.Initialize(InitializeParams(suppress_initialization_events=True))
    simulator.AdvanceTo(context.get_time() + duration)


def original_and_clone(system, context, *, t_split: float, duration: float):
    """Advances `context` to `t_split`, clones it, then advances the original
    and the clone by `duration`, each in its own new Simulator, the original
    first. Returns (original, clone).

    Both go through the same calls from the same Context, so they differ only
    if a system keeps state outside its Context (the original's run moves it
    before the clone's starts).
    """
    simulator = Simulator(system, context)
    simulator.AdvanceTo(t_split)
    clone = context.Clone()
    advance(system, context, duration)
    advance(system, clone, duration)
    return context, clone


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
    for port in ports:
        system = port.get_system()
        np.testing.assert_array_equal(
            port.Eval(system.GetMyContextFromRoot(root_a)),
            port.Eval(system.GetMyContextFromRoot(root_b)),
            err_msg=f"{system.get_name()}.{port.get_name()}")
