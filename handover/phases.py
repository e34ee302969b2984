"""The phases of the handover (III-C, IV), shared by the supervisor, planner and NMPC."""

import enum


class Phase(enum.IntEnum):
    """Which task the robot is doing; the NMPC picks its cost weights by phase.

    The integer values travel on vector ports (as floats), so they are stable.
    """

    APPROACH = 0  # motion, safety, visibility (III-C, IV-A)
    REACH = 1  # ergonomics, safety, visibility; motion off (III-C, IV-D)
    WAIT = 2  # the object is in the arm's workspace; hold it there
    TRANSFER = 3  # the person reaches for the object and takes it
    RETREAT = 4  # back to a safe distance; the run ends
    SEARCH = 5  # the person was lost from view: hold position and turn to search

    @classmethod
    def from_value(cls, value: float) -> "Phase":
        """The phase a port value names (rounded); ValueError if none."""
        try:
            return cls(int(round(float(value))))
        except ValueError:
            raise ValueError(f"phase = {value!r} is not one of "
                             f"{[p.name for p in cls]}") from None
