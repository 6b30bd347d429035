"""Topic names of the recording schema: one place, shared by the recorder, the readers and the nodes."""

SAMPLE_TOPIC = "/demo/sample"  # hetero_il_msgs/msg/DemoSample, one per step
LABEL_TOPIC = "/eval/optimality"  # hetero_il_msgs/msg/OptimalityLabel: ground truth, evaluation only
SCORE_TOPIC = "/scorer/sample_score"  # hetero_il_msgs/msg/SampleScore, in scored bags
