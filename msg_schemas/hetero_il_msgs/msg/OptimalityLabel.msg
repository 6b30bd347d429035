# Ground truth for evaluation only, on its own topic: never seen by the scorer.
std_msgs/Header header     # stamp = recording time of the labelled step
string demonstrator_id     # demonstrator of the labelled step
uint32 episode             # episode of the labelled step (matches DemoSample.episode)
uint32 step                # step of the labelled step (matches DemoSample.step)
bool optimal               # true if the step came from the optimal (expert) policy
