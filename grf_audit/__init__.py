"""grf_audit: audit the foot force sensors of walking robots against contact forces re-estimated from IMU and
kinematics (Newton-Euler + QPs after the SURALP paper), offline, from MCAP or ROS bag logs."""

__version__ = "0.1.0"
