# One robot's experience for one step (training mode), published to /robot_<i>/transition.
# Together with the other robots' transitions of the same step the trainer rebuilds the
# batched scene (observations give the neighbour structure), then runs GAE and MEPPO.

std_msgs/Header header          # stamp = simulation time of the observation
uint32 robot_id                 # robot index i
uint32 policy_version           # version of the policy that acted (PolicyUpdate.version)
Observation observation         # what the robot saw (the inputs of its local encoding)
float32[2] raw_action           # pre-squash Gaussian sample [speed, heading change] (unbounded)
float64 speed                   # executed speed [m/s]
float64 heading_change          # executed heading change [rad]
int32 target_index              # chosen target
int32 previous_target           # target of this robot's previous command in this episode, -1 before
                                # its first (the model's own_intent column of what it saw)
float64 previous_heading_change # executed heading change of that previous command [rad], 0
                                # before its first (the model's last_turn column, times max_turn)
float32 log_prob                # log pi(a|s) of the whole action (motion + target)
float32 entropy                 # entropy estimate of pi(.|s) [nats], for the MEPPO reward
float32 value                   # critic estimate V(s)
float32 reward                  # extrinsic reward r_ex received after the action
bool done                       # the robot's episode ended with this step (arrived, collided)
bool truncated                  # the episode hit its step limit with this step

Auth auth                       # sender, run, sequence number and signature (Auth.msg)
