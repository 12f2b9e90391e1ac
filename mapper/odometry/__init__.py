"""Navigation: DVL/IMU/pressure dead reckoning (filterpy EKF) and a 6-DOF iSAM2 pose graph
(GTSAM) with depth, attitude, odometry or IMU-preintegration, DVL and sonar ICP factors."""

from mapper.odometry.config import NavConfig, NavError
from mapper.odometry.dead_reckoning import NavWarning
from mapper.odometry.navigator import FramePlacement, Navigator

__all__ = ["FramePlacement", "NavConfig", "NavError", "NavWarning", "Navigator"]
