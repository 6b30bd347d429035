# One recorded step of one demonstrator: the per-step schema written into bags.
std_msgs/Header header     # stamp = time the step was recorded
string demonstrator_id     # which operator/policy of the fleet produced this step
uint32 episode             # episode number within this demonstrator's recording, from 0
uint32 step                # step number within the episode, from 0
float32[] state            # observation before the action (environment units, length state_dim)
float32[] action           # action taken in that state (environment units, length action_dim)
