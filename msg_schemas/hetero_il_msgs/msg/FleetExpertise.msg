# Expertise estimate of the whole fleet, the result of one scorer run.
# Values of `alignment`: the core's alignment statuses (core/alignment.py AlignmentStatus; a test keeps them equal).
string ALIGNMENT_VERIFIED="verified"            # the expert agreed with the predicted labels
string ALIGNMENT_FLIPPED="flipped"              # the expert said they were upside down: scores and alpha flipped
string ALIGNMENT_INCONSISTENT="inconsistent"    # the answers contradict each other: f left as trained
string ALIGNMENT_NO_ANSWER="no_answer"          # queries asked, nobody answered
string ALIGNMENT_NOT_REQUESTED="not_requested"  # no expert was asked (wait_for_verdict false or n_queries 0)
string ALIGNMENT_TIMEOUT="timeout"              # no verdict before verdict_timeout_s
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
string alignment                          # one of the ALIGNMENT_* values above
string model_dir                          # directory where the selected model was saved
string model                              # Stage 1 model: paper | components | consensus | mixture
bool trusted                              # false: the estimate failed a trust check; trust_reasons say which and what to do
string[] trust_reasons                    # empty when trusted
string[] trust_cautions                   # trusted or not: what the estimate does not support (the operators' order, say)
float64 interval_level                    # nominal coverage of every alpha_low..alpha_high (e.g. 0.9)
