# Parameters of the scorer node, at their defaults (written from hetero_il_ros/app/settings.py).
# Use: ros2 run hetero_il_ros scorer --ros-args --params-file scorer.yaml
/**:
  ros__parameters:
    # folder for the model, scores and the restart cache (resume)
    output_dir: "scorer_output"
    # start once this many demonstrators are complete (0: when chunks stop coming) (>= 0)
    expected_demonstrators: 0
    # with expected_demonstrators 0: quiet time before starting, s (>= 0)
    settle_s: 3.0
    # hold the expertise until an expert verdict arrives (or the timeout)
    wait_for_verdict: true
    # longest wait for a verdict, s (>= 0)
    verdict_timeout_s: 120.0
    # scores per published ScoreChunk (>= 1)
    score_chunk_size: 10000
    # skip (with a warning) a demonstrator with fewer usable samples than this (>= 1)
    min_samples: 20
    # an unanswered alignment query expires after this, s (>= 0)
    query_ttl_s: 600.0
    # unanswered queries kept at once; a new one drops the oldest (>= 1)
    max_open_queries: 8
    # torch threads for training (>= 1)
    torch_threads: 1
    # fleet location: a folder with one bag (or sub-folder) per demonstrator, or a fleet.yaml manifest; the fleet settings (state_topic, ...) override the manifest's
    fleet: ""
    # auto: the paper's one shared suboptimal policy where it fits the fleet, else consensus (pi* is what every operator shares), or mixture where skill switches inside episodes; paper; consensus; mixture (pi* shared, judged by the action in each state, skill switching inside episodes: for operators who lapse); components (one of paper | components | consensus | mixture | auto)
    model: "auto"
    # expertise update rule (one of hard | soft | posterior | hybrid)
    e_step: "hard"
    # label each sample alone (the paper) or pool f over its episode (one of sample | episode | markov)
    pool: "episode"
    # with pool episode: how many final E-steps pool (>= 1)
    pool_steps: 2
    # random EM restarts R (>= 1)
    restarts: 5
    # M-step epochs per restart (>= 1)
    epochs: 50
    # Adam learning rate of f (>= 0)
    lr: 0.0001
    # minibatch size (>= 1)
    batch_size: 1000
    # alignment queries asked of the expert (>= 0)
    n_queries: 5
    # with each alignment query, samples drawn at random from each label for the expert to check (the labels' precision: too few confirmed optimal marks the result untrusted) (0 to 200)
    label_checks: 5
    # random seed (>= 0)
    seed: 0
    # torch device: cpu, or cuda where present
    device: "cpu"
    # arithmetic of f's training steps: auto (bfloat16 where the CPU computes it natively, else float32), float32, or bfloat16; scoring is float32 always (one of auto | float32 | bfloat16)
    precision: "auto"
    # fraction of each demonstrator held out to test that f predicts (0 to 0.49)
    holdout: 0.1
    # a restart must beat the priors on held-out data by this many standard errors (>= 0)
    min_heldout_t: 2.0
    # a restart is kept only if Var(alpha) exceeds this (>= 0)
    dispersion_eps: 0.0005
    # live view of the fit: a Rerun .rrd recording (open it with `rerun FILE`) (one of none | rerun)
    viewer: "none"
    # the recording's path, ending in .rrd (default: stage1.rrd in the output folder)
    viewer_out: ""
    # also stream the recording while it is made to a running viewer at this gRPC address, e.g. rerun+http://127.0.0.1:9876/proxy (what a plain `rerun` listens on)
    viewer_url: ""
