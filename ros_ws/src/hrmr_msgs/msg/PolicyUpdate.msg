# A new version of the shared policy, published by the trainer (reliable, transient local).
# Robots verify sha256 over the checkpoint bytes before they load it.

std_msgs/Header header          # stamp = time of publication
uint32 version                  # monotonically increasing policy version, from 0
string sha256                   # hex digest of the checkpoint file's bytes
string uri                      # file:// path of the checkpoint, empty when the bytes are inline
uint8[] checkpoint              # the checkpoint file's bytes (torch.save format), empty when uri is set

Auth auth                       # sender, run, sequence number and signature (Auth.msg)
