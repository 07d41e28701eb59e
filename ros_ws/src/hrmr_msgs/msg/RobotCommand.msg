# One robot's command for one step, published to /robot_<i>/command.
# Unicycle kinematics: the robot turns by heading_change, then drives at speed for one dt.
# Holonomic kinematics: the robot moves at speed along (current heading + heading_change).

std_msgs/Header header     # stamp = simulation time of the observation it answers
uint32 robot_id            # robot index i
uint32 episode             # episode of the observation it answers
uint32 step                # step of the observation it answers
float64 speed              # [m/s], in [0, v_pref]
float64 heading_change     # [rad], in [-max_turn, +max_turn] (default 60 deg = pi/3)
int32 target_index         # index of the chosen target in Observation.target_positions

Auth auth                       # sender, run, sequence number and signature (Auth.msg)
