# A block of consecutive samples of one demonstrator: live transport from ingest to scorer.
string source_id           # name of the ingest node that sent this chunk
string demonstrator_id     # demonstrator whose samples these are
string bag_path            # bag the samples were read from
uint64 chunk_index         # sequence number of this chunk within this demonstrator, from 0
uint64 first_index         # index of the first sample of this chunk within this demonstrator
uint32 state_dim           # length of one state vector
uint32 action_dim          # length of one action vector
float32[] states           # row-major num_samples x state_dim
float32[] actions          # row-major num_samples x action_dim
uint32[] episodes          # episode of each sample (length num_samples)
uint32[] steps             # step within its episode of each sample (length num_samples)
int64[] stamps_ns          # bag receive time of each sample, ns (length num_samples; empty: not recorded)
uint32 crc32               # zlib.crc32 of the states bytes then the actions bytes (integrity check)
bool last                  # true on the final chunk of this demonstrator
uint64 total_samples       # samples sent for this demonstrator in all; set on the last chunk only
