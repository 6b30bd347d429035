# Learned optimality score of one sample, written into scored bags.
std_msgs/Header header     # stamp = recording time of the scored step
string demonstrator_id     # demonstrator of the scored step
uint32 episode             # episode of the scored step (matches DemoSample.episode)
uint32 step                # step of the scored step (matches DemoSample.step)
uint64 index               # index of the sample within this demonstrator's samples, from 0
float32 score              # estimated probability in [0, 1] that the sample is optimal
