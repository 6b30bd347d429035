# Progress of the SAC policy trainer on the learned reward, published per iteration.
# Values of `phase` (app/contracts.py TrainerPhase; a test keeps them equal).
string PHASE_TRAINING="training"   # an iteration finished, more follow
string PHASE_DONE="done"           # the last iteration finished and the final policy is saved
string PHASE_FAILED="failed"       # training failed: `message` says why; the node exits with code 1
std_msgs/Header header     # stamp = time of the report
string phase               # one of the PHASE_* values above
uint32 iteration           # training iteration, from 0
uint64 env_steps           # environment steps taken so far in total
float64 eval_return        # mean undiscounted true return of evaluation episodes (NaN if the env has no true reward)
float64 surrogate_reward   # mean learned (surrogate) reward per step
uint64 dopt_size           # samples currently in the estimated optimal set D_opt
uint64 dopt_changes        # samples that entered or left D_opt since the previous iteration
uint32 stable_iterations   # consecutive iterations with D_opt unchanged (counts towards dopt_frozen)
bool dopt_frozen           # true once D_opt stopped being re-estimated (stable long enough); training goes on
string message             # human-readable detail
