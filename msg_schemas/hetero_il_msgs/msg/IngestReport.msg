# Outcome of ingesting one demonstrator's bag.
string demonstrator_id     # demonstrator the report is about
string bag_path            # bag that was read
string status              # ok | partial (some samples rejected) | failed (nothing accepted)
uint64 accepted            # samples accepted and forwarded
uint64 rejected            # samples rejected (malformed, wrong dimension, non-finite, ...)
string[] reasons           # human-readable reasons for the rejections or the failure
