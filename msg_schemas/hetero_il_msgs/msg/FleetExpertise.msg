# Expertise estimate of the whole fleet, the result of one scorer run.
std_msgs/Header header                    # stamp = time the estimate was published
string run_id                             # identifier of the scorer run
DemonstratorExpertise[] demonstrators     # one entry per demonstrator
string e_step                             # EM E-step used: hard | soft | posterior | hybrid
string pool                               # sample | episode: whether f was pooled over each episode
float64 homogeneity                       # nats/sample: skill constant per episode vs per sample; < 0: use pool sample; NaN: no episodes
uint32 restarts_total                     # EM restarts run
uint32 restarts_accepted                  # restarts that passed the acceptance checks
uint32 selected_restart                   # index of the restart whose model was kept
float64 dispersion                        # Var of alpha across demonstrators (unitless)
string alignment                          # verified | flipped | timeout | not_requested
string model_dir                          # directory where the selected model was saved
string model                              # Stage 1 model: paper | components | consensus
bool trusted                              # false: the estimate failed a trust check; trust_reasons say which and what to do
string[] trust_reasons                    # empty when trusted
float64 interval_level                    # nominal coverage of every alpha_low..alpha_high (e.g. 0.9)
