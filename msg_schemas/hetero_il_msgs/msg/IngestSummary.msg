# Running summary of one ingest node over all the bags it was given.
std_msgs/Header header     # stamp = time the summary was published
string source_id           # name of the ingest node
IngestReport[] reports     # one report per demonstrator bag processed so far
bool finished              # true once every bag has been processed
