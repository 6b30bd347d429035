demonstrators:
  demonstrator_0:
    alpha: 0.1
    realised_alpha: 0.1
    suboptimal_policy: 0
    episodes: 21
    complete_episode_returns:
    - 609.32
    - 611.53
    - 611.71
    - 610.17
    - 611.11
    - 609.79
    - 611.66
    - 613.92
    - 611.31
    - 608.99
    - 609.65
    - 613.43
    - 607.09
    - 611.73
    - 613.62
    - 610.2
    - 610.54
    - 607.87
    - 608.71
  demonstrator_1:
    alpha: 0.26
    realised_alpha: 0.26
    suboptimal_policy: 0
    episodes: 19
    complete_episode_returns:
    - 613.8
    - 612.21
    - 613.09
    - 611.45
    - 611.22
    - 608.96
    - 611.09
    - 608.92
    - 612.28
    - 609.35
    - 613.22
    - 611.27
    - 614.32
    - 612.35
    - 614.3
    - 609.98
    - 3241.69
  demonstrator_2:
    alpha: 0.42000000000000004
    realised_alpha: 0.42
    suboptimal_policy: 0
    episodes: 16
    complete_episode_returns:
    - 611.97
    - 609.86
    - 611.19
    - 609.62
    - 611.78
    - 609.33
    - 614.69
    - 612.77
    - 1612.57
    - 609.26
    - 608.99
    - 609.96
    - 609.09
    - 3247.79
  demonstrator_3:
    alpha: 0.58
    realised_alpha: 0.58
    suboptimal_policy: 0
    episodes: 13
    complete_episode_returns:
    - 609.22
    - 3193.11
    - 609.84
    - 610.25
    - 609.44
    - 612.48
    - 613.55
    - 606.68
    - 612.05
    - 611.9
    - 3249.81
  demonstrator_4:
    alpha: 0.74
    realised_alpha: 0.74
    suboptimal_policy: 0
    episodes: 10
    complete_episode_returns:
    - 610.61
    - 3221.68
    - 609.48
    - 611.61
    - 3204.27
    - 611.86
    - 609.31
    - 3206.59
  demonstrator_5:
    alpha: 0.9
    realised_alpha: 0.9
    suboptimal_policy: 0
    episodes: 8
    complete_episode_returns:
    - 610.13
    - 3205.68
    - 3229.33
    - 3234.94
    - 612.83
    - 3214.92
recording:
  env_id: Hopper-v5
  samples_per_demonstrator: 5000
  storage: mcap
  seed: 0
  stochastic_actions: false
  mixture: separate
  preset: general
  suboptimal: shared
  policies: bags/policies/Hopper-v5
