# Parameters of the trainer node, at their defaults (written from hetero_il_ros/app/settings.py).
# Use: ros2 run hetero_il_ros trainer --ros-args --params-file trainer.yaml
/**:
  ros__parameters:
    # gymnasium MuJoCo task the policy is trained in (a task gymnasium has registered, such as Hopper-v5)
    env_id: "Hopper-v5"
    # Stage 2 method (one of scoring | scoring_no_relabel | scoring_no_early_stop | scoring_per_sample | gail | wgail | bc | bc_d_opt | scoring_bc_init | scoring_bc | scoring_rlpd | scoring_rlpd_bc_init | scoring_rlpd_bc | scoring_rlpd_bc_utd1)
    method: "scoring_rlpd_bc"
    # checkpoints and final policy; resumed when it has one
    checkpoint_dir: "trainer_output"
    # Stage 2 iterations in total (a resumed run counts on) (>= 1)
    iterations: 30
    # SAC env steps per iteration (>= 1)
    env_steps: 5000
    # Adam updates of the reward model f per iteration (>= 1)
    f_steps: 200
    # arithmetic of the reward model f's training steps: auto (bfloat16 where the CPU computes it natively, else float32), float32, or bfloat16; scoring is float32 always (one of auto | float32 | bfloat16)
    f_precision: "auto"
    # evaluation episodes per iteration (>= 1)
    eval_episodes: 5
    # random seed (env, SAC, f updates) (>= 0)
    seed: 0
    # random warm-up env steps before iteration 1 (>= 0)
    learning_starts: 1000
    # torch threads for training (>= 1)
    torch_threads: 1
