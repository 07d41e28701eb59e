"""The learning side (ROS-free): the HRMR-Navi model, ablations, baselines and MEPPO/PPO2."""
