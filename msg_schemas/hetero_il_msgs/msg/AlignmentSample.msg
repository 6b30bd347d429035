# One sample shown to the expert to check which side of the classifier is "optimal".
string demonstrator_id     # demonstrator of the sample
uint64 index               # index of the sample within this demonstrator's samples
float32[] state            # observation (environment units)
float32[] action           # action taken (environment units)
float32 score              # estimated probability in [0, 1] that the sample is optimal
bool predicted_optimal     # optimality label the scorer predicts for this sample
