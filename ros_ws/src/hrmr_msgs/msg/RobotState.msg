# State of one robot at one simulation step.
# Units: SI (m, m/s, rad); frame: world (arena centred at the origin, x right, y up).

uint8 STATUS_ACTIVE=0      # still moving towards a target
uint8 STATUS_ARRIVED=1     # reached and claimed a target; holds still there
uint8 STATUS_COLLIDED=2    # collided this episode

std_msgs/Header header     # stamp = simulation time; frame_id = "world"
uint32 id                  # robot index i (its nodes live in namespace /robot_<i>)
float64[2] position        # [px, py] [m]
float64[2] velocity        # [vx, vy] [m/s]
float64 heading            # theta [rad], counter-clockwise from +x, in (-pi, pi]
float64 radius             # [m]
int32 claimed_target       # index of the target this robot claimed, -1 if none
uint8 status               # one of STATUS_*
