# The outcome of one episode, published by the simulator when the episode ends.

uint8 OUTCOME_SUCCESS=0         # every target claimed by a distinct robot, no collision, in time
uint8 OUTCOME_COLLISION=1       # any collision (robot-robot or robot-obstacle)
uint8 OUTCOME_TIMEOUT=2         # step limit reached otherwise

std_msgs/Header header          # stamp = simulation time at the end of the episode
uint32 episode                  # episode counter, from 0
uint8 outcome                   # one of OUTCOME_*
uint32 steps                    # steps taken
uint32[] robot_ids              # length N
float64[] arrival_times         # length N: time each robot claimed its target [s], -1 if it did not
float64 extra_time              # mean over robots of arrival time - straight distance / v_pref [s]; -1 unless success
float64 mean_reward             # episode reward summed over steps, averaged over robots

Auth auth                       # sender, run, sequence number and signature (Auth.msg)
