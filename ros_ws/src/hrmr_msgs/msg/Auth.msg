# Who sent a message, for which run, in which order, and the proof of it (issue 13).
# `tag` holds one HMAC-SHA256 per receiver, in the order of `receivers`, each keyed with the
# key of the link sender <-> receiver (the run's keyring) and computed over the message's
# canonical bytes (every field but `tag`, see hrmr_msgs_py/auth.py).

string sender        # node identity: simulator, robot_<i>, trainer
uint64 run_id        # the launch's id: messages of another run (or launch) are dropped
uint64 seq           # per-sender counter, strictly increasing: a replayed message is dropped
string[] receivers   # the identities the message is tagged for
uint8[] tag          # 32 bytes per receiver; empty when the run is --insecure
