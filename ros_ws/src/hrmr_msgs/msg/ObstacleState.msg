# Observable state of one obstacle (moving ones are driven by ORCA / RVO2).
# Its goal, preferred speed and ORCA parameters are hidden from the robots.
# Units: SI (m, m/s); frame: world.

std_msgs/Header header     # stamp = simulation time; frame_id = "world"
uint32 id                  # obstacle index
float64[2] position        # [px, py] [m]
float64[2] velocity        # [vx, vy] [m/s]; zero for static obstacles
float64 radius             # radius of the obstacle's circumcircle [m]
bool is_static             # true for the static obstacles of the hybrid scenario
