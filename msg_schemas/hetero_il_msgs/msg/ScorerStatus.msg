# Progress of the scorer, published periodically.
std_msgs/Header header     # stamp = time of the status
string phase               # waiting | training | awaiting_verdict | done | failed
uint32 restart             # current EM restart, from 0
uint32 restarts_total      # EM restarts planned
uint32 epoch               # current training epoch within the restart, from 0
uint32 epochs_total        # training epochs planned per restart
float64 dispersion         # current Var of alpha across demonstrators (unitless)
float64 eta_s              # estimated seconds until done (NaN if unknown)
string message             # human-readable detail, e.g. the failure reason
