"""The ROS 2 runtime of HRMR-Navi: robot and trainer nodes, recorder, launcher, `hrmr` CLI."""
