# Estimated expertise of one demonstrator.
string demonstrator_id     # demonstrator the estimate is about
float64 alpha              # estimated expertise in [0, 1] (higher = more of its samples optimal)
uint64 num_samples         # samples used for the estimate
uint64 num_dropped         # samples received but dropped (failed validation)
float64 alpha_low          # lower bound of alpha's interval (FleetExpertise.interval_level, nominal)
float64 alpha_high         # upper bound of that interval
