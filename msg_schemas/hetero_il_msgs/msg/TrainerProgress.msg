# Progress of the SAC policy trainer on the learned reward, published per iteration.
std_msgs/Header header     # stamp = time of the report
uint32 iteration           # training iteration, from 0
uint64 env_steps           # environment steps taken so far in total
float64 eval_return        # mean undiscounted true return of evaluation episodes (NaN if the env has no true reward)
float64 surrogate_reward   # mean learned (surrogate) reward per step
uint64 dopt_size           # samples currently in the estimated optimal set D_opt
uint64 dopt_changes        # samples that entered or left D_opt since the previous iteration
uint32 stable_iterations   # consecutive iterations with D_opt stable (early-stop counter)
bool early_stopped         # true if training stopped early (D_opt stable)
string message             # human-readable detail
