"""Whether the servo follows the high level's setpoints: its statuses (a watchdog trip means our setpoints came
late) and its liveliness (gone: there is nothing to command)."""
from __future__ import annotations

from ballplate_common import messages as msgs


class ServoWatch:
    """A status is looked at by the first frame stamped after it was available; a trip counts only after
    ``trip_grace`` s from our first setpoint (an older one is left over, e.g. from a restart)."""

    def __init__(self, trip_grace: float):
        self.trip_grace = trip_grace
        self.statuses: list[tuple[float, msgs.ServoStatus]] = []
        self.seen = False
        self.alive = True

    def add(self, st: msgs.ServoStatus, available: float) -> None:
        self.statuses.append((available, st))
        if len(self.statuses) > 256:
            del self.statuses[:-256]

    def on_alive(self, alive: bool) -> None:
        if alive:
            self.seen = True
        self.alive = alive

    def check(self, stamp: float, first_setpoint_stamp: float | None) -> str | None:
        """Why the servo is not following us (a fresh watchdog trip, or it is gone), or None."""
        usable = [(avail, st) for avail, st in self.statuses if avail < stamp]
        self.statuses = [(a, st) for a, st in self.statuses if a >= stamp]
        if first_setpoint_stamp is not None:
            for avail, st in usable:
                if st.watchdog_tripped and avail > first_setpoint_stamp + self.trip_grace:
                    return f"servo watchdog tripped (mode {st.mode}, setpoint age {st.setpoint_age:.3f} s)"
        if self.seen and not self.alive:
            return "servo gone (liveliness lost)"
        return None
