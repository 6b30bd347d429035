# Progress of the scorer, published periodically.
# Values of `phase` (app/contracts.py ScorerPhase; a test keeps them equal).
string PHASE_WAITING="waiting"                    # collecting the fleet
string PHASE_TRAINING="training"                  # Stage 1 is fitting
string PHASE_AWAITING_VERDICT="awaiting_verdict"  # a model is held; an alignment verdict is awaited
string PHASE_DONE="done"                          # expertise and scores are published
string PHASE_FAILED="failed"                      # Stage 1 failed: `message` says why; the node exits with code 1
std_msgs/Header header     # stamp = time of the status
string phase               # one of the PHASE_* values above
string model               # while training, the Stage 1 model being trained: paper (EM restarts), consensus (cross-fitted folds) or mixture (one EM); then the model of the fit held
uint32 restart             # current unit of that model while training, from 0: an EM restart (paper) or a fold (consensus)
uint32 restarts_total      # units of that model: restarts planned, or folds
uint32 epoch               # current training epoch within the unit
uint32 epochs_total        # training epochs planned per unit
float64 dispersion         # current Var of alpha across demonstrators (unitless)
float64 eta_s              # estimated seconds until done (NaN if unknown)
string message             # human-readable detail, e.g. the failure reason
