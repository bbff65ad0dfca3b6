"""The high level: stereo vision, Kalman filter, planner, IPBC/PID, allocation, orientation odometry."""
