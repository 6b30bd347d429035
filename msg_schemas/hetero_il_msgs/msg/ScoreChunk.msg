# A block of consecutive per-sample scores of one demonstrator.
std_msgs/Header header     # stamp = time the chunk was published
string run_id              # scorer run that produced the scores
string demonstrator_id     # demonstrator the scores belong to
uint64 first_index         # index of the first score's sample within this demonstrator
float32[] scores           # estimated probability in [0, 1] that each sample is optimal
bool last                  # true on the final chunk of this demonstrator
