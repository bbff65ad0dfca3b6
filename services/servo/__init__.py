"""The 200 Hz joint servo: plate roll/pitch setpoints to joint commands, with limits and a watchdog."""
