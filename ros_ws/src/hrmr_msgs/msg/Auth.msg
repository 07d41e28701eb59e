# Who sent a message, for which run, in which order, and the proof of it (issue 13).
# The tag is an Ed25519 signature by the sender's key of the whole message serialised (CDR)
# with this `tag` left empty; receivers hold every node's public key (the run's keyring).

string sender        # node identity: simulator, robot_<i>, trainer
uint64 run_id        # the run's id (from its keyring): messages of another run are dropped
uint64 seq           # per-sender counter, strictly increasing: a replayed message is dropped
uint8[] tag          # the signature; empty when the run is --insecure
