"""The robot process's parts, one concern each; :mod:`hil_sim.robot_process` puts them together.

* :mod:`~hil_sim.process.config`: :class:`RobotProcessConfig`, its validation and the driver it names;
* :mod:`~hil_sim.process.io`: the loop's I/O seam, :class:`LoopIO` (no bus) and :class:`ZenohIO` (the bus);
* :mod:`~hil_sim.process.loop`: :class:`RobotLoop`, lockstep or realtime pacing, the safe state;
* :mod:`~hil_sim.process.command_stream`: realtime, the servo's commands resampled at each period;
* :mod:`~hil_sim.process.stats`: :class:`LoopStats`, what the loop counts.
"""
