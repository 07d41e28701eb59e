# One robot's communication message for one step and one hop (attention-based communication, Sec. IV-B3).
# Receivers use it only when the sender is within their communication range and the
# episode, step and hop match their own.

std_msgs/Header header     # stamp = simulation time; frame_id = "world"
uint32 sender_id           # robot index of the sender
uint32 episode             # episode the message belongs to
uint32 step                # step the message belongs to
uint8 hop                  # communication hop, from 0 to K-1
float64[2] sender_position # [px, py] of the sender [m], world frame (for the range check)
float32[] query            # Q = W_Q h, length d (default 128)
float32[] key              # K = W_K h, length d
float32[] value            # V = W_V h, length d

Auth auth                       # sender, run, sequence number and signature (Auth.msg)
