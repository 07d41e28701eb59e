# The whole world at one step (ground truth, for recording, visualisation and the trainer).
# Matrices are flat, row-major float64 arrays.  Units: SI (m, m/s, rad); frame: world.

std_msgs/Header header          # stamp = simulation time; frame_id = "world"
uint32 episode                  # episode counter, from 0
uint32 step                     # step within the episode, from 0
float64 arena_size              # side of the square arena centred at the origin [m]
float64 dt                      # simulation time step [s]

uint32[] robot_ids              # length N
float64[] robot_states          # N x 6, rows [px, py, vx, vy, heading, radius]
int32[] robot_claimed_target    # length N, -1 if none
uint8[] robot_status            # length N, RobotState.STATUS_*

uint32[] obstacle_ids           # length M
float64[] obstacle_states       # M x 5, rows [px, py, vx, vy, radius]
bool[] obstacle_static          # length M

float64[] target_positions      # N_t x 2, rows [px, py]
int32[] target_claimed_by       # length N_t, robot id or -1

Auth auth                       # sender, run, sequence number and signature (Auth.msg)
