"""Fault injection for ``ballplate run --fault SPEC`` and the malformed-message flood (docs/FAULTS.md), by concern:
:mod:`.spec` (what a fault may say, the processes' config for it), :mod:`.injector` (injecting it at its
simulated time, the end of a fault run, the rejection counters), :mod:`.outcome` (what it did, from the records)
and :mod:`.flood` (``python -m ballplate.lab.faults flood``). Here: the names the launcher, the CLI and the
tests use."""
from .injector import FaultInjector, merge_counters
from .outcome import LEVEL_TOL, plate_settling
from .spec import check_faults, launcher_overrides, needs_router_process, target_of

__all__ = ["LEVEL_TOL", "FaultInjector", "check_faults", "launcher_overrides", "merge_counters",
           "needs_router_process", "plate_settling", "target_of"]
