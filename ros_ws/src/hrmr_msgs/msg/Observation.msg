# One robot's local observation for one step, published by the simulator to /robot_<i>/observation.
# The observed agents are those within the detection range of the ego robot.
# Matrices are flat, row-major float64 arrays so that they convert to numpy without copies per element.
# Units: SI (m, m/s, rad); frame: world (the robot turns them into its own frame).

std_msgs/Header header          # stamp = simulation time; frame_id = "world"
uint32 episode                  # episode counter of the simulator, from 0
uint32 step                     # step within the episode, from 0
uint32 step_limit               # episode step limit (t_limit = step_limit * dt)
float64 v_pref                  # the ego robot's preferred (maximum) speed [m/s]
float64 max_turn                # bound of the heading change per step [rad]
RobotState ego                  # the observing robot

uint32[] robot_ids              # ids of the observed robots, length n_r
float64[] robot_states          # n_r x 6, rows [px, py, vx, vy, heading, radius] [m, m/s, rad]
uint8[] robot_status            # length n_r, RobotState.STATUS_* of each observed robot
int32[] robot_intents           # length n_r: the target index each observed robot heads for
                                # (its last command), -1 before its first; what it announces

uint32[] obstacle_ids           # ids of the observed obstacles, length n_o
float64[] obstacle_states       # n_o x 5, rows [px, py, vx, vy, radius] [m, m/s]

float64[] target_positions      # n_t x 2, rows [px, py] [m]; all targets, known to every robot
int32[] target_claimed_by       # length n_t: id of the robot that claimed each target, -1 if free

uint32[] comm_neighbor_ids      # robots within communication range now (the radio's neighbour
                                # table): whose CommMessages to wait for in each hop

# Training (filled in every observation; robots in training mode read them): the outcome of
# the ego robot's previous action, i.e. of the step (step - 1) -> step of this episode.
float32 reward                  # extrinsic reward r_ex of that action (0 at step 0)
bool done                       # the ego robot's return ended with it (arrived, collided, end)
bool truncated                  # the episode ended at its step limit with it
bool terminal                   # the episode is over for this robot: no command is wanted; the
                                # observation only closes the previous transition (training)
uint32[] present_ids            # every robot in the arena at this step (the trainer's scene);
                                # for a terminal observation: the robots it goes to

Auth auth                       # sender, run, sequence number and signature (Auth.msg)
