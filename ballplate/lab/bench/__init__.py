"""``ballplate bench``: speed measured on the machine it runs on, as figures (never asserted in tests).

Every measurement returns a dict of statistics (``n``, ``min``, ``median``, ``p99``, ``max``; the unit is in
the key of the figure). The machine stalls for 10-100 ms several times every ten seconds, so maxima contain
stalls; the servo's period error is reported beside a bare absolute-deadline reference loop measured at the
same time in another process, and their p99 ratio is the figure that means something.

Figures (see :func:`run_bench`):

* ``zenoh_rtt_us``: bench -> router -> echo process -> router -> bench, 64 B and one 640x480 stereo pair.
* ``render_ms_per_stereo_pair``: :class:`hil_sim.renderer.StereoRenderer` ``render()`` (both images, noise).
* ``vision_ms_per_stereo_pair``: :class:`StereoBallTracker` ``process()`` per pair (edge fit in both images,
  plate-constrained triangulation, Kalman update), ``tracking`` (locked from the previous pair) and
  ``detection`` (no lock: Hough search, refinement, triangulation, filter initialisation) separately.
* ``plan_ms``: :func:`ballplate_common.planner.plan` per plan, paper and shortest modes, seeded random
  start/goal positions (|x|, |y| <= 0.1 m) and random goal orientations.
* ``servo_period_error_us`` / ``reference_period_error_us`` / ``servo_vs_reference_p99_ratio``: from a realtime
  run of the full stack (``ballplate run --clock realtime``, pybullet driver): ``|t_k - t_(k-1) - 5 ms|``
  between consecutive ticks of the servo's own absolute-deadline timer (its ``timing_log``), and of a bare
  absolute-deadline ``time.sleep`` loop (same re-anchoring rule as the servo's timer) run in a separate
  process over the same wall-clock window.
* ``e2e_latency_ms``: same realtime run; from the start of the robot period that captured (rendered and
  published) a stereo pair to the arrival at the servo's loop of the plate setpoint the high level computed
  from that pair (all processes log ``time.monotonic()``, which is system-wide on Linux).
* ``lockstep_rtf``: simulated seconds per wall second of the robot loop in a lockstep run of
  ``paper-test-1`` (full rendering and vision), pybullet and kinematic drivers.
* ``cpu_ms_per_sim_s``: the same runs' CPU time (user + system, /proc) of each process (robot, servo, high
  level, launcher, which hosts the Zenoh router, and its threads by name) per simulated second, over the robot's
  streaming window: a saving shows even when the machine is too loaded for wall time to mean anything.
* ``highlevel_frame_ms``: one high-level frame (vision, filter, phases, control, allocation, encoding and Zenoh
  ``put`` of its outputs) offline on rendered ``paper-test-1`` views of a perfect plant, wall and CPU.
* ``realtime_under_load``: a realtime ``paper-test-1`` run with two CPU hogs (busy loops, nice 0) started by
  the bench: its outcome and true final errors (report.json) and the servo's period figure.

``--only`` (``run_bench(only=...)``) measures a subset; ``realtime_overrides`` (``--realtime-priority``,
``--cpus``) puts the servo and the robot loop of the realtime runs under SCHED_FIFO / pinned CPUs.

A figure that cannot be measured is ``{"error": "..."}`` in its place, never a made-up number.

Layout: :mod:`.core` (the figures, :func:`run_bench`), one module per group of measurements
(:mod:`.components`, :mod:`.highlevel_frame`, :mod:`.zenoh_rtt`, :mod:`.realtime`, :mod:`.lockstep`,
:mod:`.campaign_throughput`; :mod:`.stack_runs` and :mod:`.cpu` under the stack runs), :mod:`.summary` (the
text output), and the helper processes, each a module run with ``python -m ballplate.lab.bench.<name>``
(``router_process``, ``echo_process``, ``reference_process``, ``stack_process``, ``hog_process``).
"""
from .bench_plan import FULL, QUICK, BenchPlan
from .campaign_throughput import campaign_trials_per_hour
from .components import bench_scene, driver_step_ms, plan_ms, render_ms, vision_ms
from .core import FIGURES, OPTIONAL_FIGURES, REALTIME_KEYS, parse_only, run_bench
from .cpu import CpuSampler, cpu_figure
from .highlevel_frame import highlevel_frame_ms
from .lockstep import lockstep_rtf
from .machine import load_average, machine_info
from .realtime import e2e_figure, e2e_samples, realtime_figures, realtime_under_load
from .reference_loop import deadline_ticks, reference_loop
from .samples import PERIOD, period_errors_us, period_figure, period_figure_segments, stats, timed
from .stack_runs import StackRun, run_outcome, run_stack
from .summary import summary_lines
from .zenoh_rtt import zenoh_rtt_us

__all__ = [
    "BenchPlan", "CpuSampler", "FIGURES", "FULL", "OPTIONAL_FIGURES", "PERIOD", "QUICK", "REALTIME_KEYS", "StackRun",
    "bench_scene", "campaign_trials_per_hour", "cpu_figure", "deadline_ticks", "driver_step_ms", "e2e_figure",
    "e2e_samples", "highlevel_frame_ms", "load_average", "lockstep_rtf", "machine_info", "parse_only",
    "period_errors_us", "period_figure", "period_figure_segments", "plan_ms", "realtime_figures",
    "realtime_under_load", "reference_loop", "render_ms", "run_bench", "run_outcome", "run_stack", "stats",
    "summary_lines", "timed", "vision_ms", "zenoh_rtt_us",
]
