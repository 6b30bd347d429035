demonstrators:
  demonstrator_0:
    alpha: 0.1
    realised_alpha: 0.1
    suboptimal_policy: 0
    episodes: 23
    complete_episode_returns:
    - 571.13
    - 604.85
    - 601.37
    - 601.41
    - 405.92
    - 582.72
    - 589.44
    - 617.85
    - 602.45
    - 580.49
    - 596.36
    - 386.66
    - 609.82
    - 834.58
    - 583.77
    - 629.93
    - 628.73
    - 600.97
    - 384.59
    - 593.41
    - 605.97
  demonstrator_1:
    alpha: 0.26
    realised_alpha: 0.26
    suboptimal_policy: 0
    episodes: 21
    complete_episode_returns:
    - 381.16
    - 607.12
    - 610.38
    - 603.84
    - 620.52
    - 629.37
    - 577.09
    - 611.36
    - 468.81
    - 603.46
    - 448.75
    - 590.73
    - 601.42
    - 3276.29
    - 543.0
    - 600.17
    - 381.75
    - 605.09
    - 583.63
  demonstrator_2:
    alpha: 0.42000000000000004
    realised_alpha: 0.42
    suboptimal_policy: 0
    episodes: 18
    complete_episode_returns:
    - 606.28
    - 568.72
    - 615.69
    - 616.08
    - 592.62
    - 614.07
    - 401.25
    - 3263.1
    - 432.21
    - 607.4
    - 580.37
    - 3234.29
    - 603.48
    - 563.74
    - 596.93
    - 612.6
  demonstrator_3:
    alpha: 0.58
    realised_alpha: 0.58
    suboptimal_policy: 0
    episodes: 14
    complete_episode_returns:
    - 560.71
    - 3235.8
    - 385.01
    - 585.0
    - 606.63
    - 3278.52
    - 609.13
    - 572.25
    - 407.81
    - 570.23
    - 562.34
    - 591.62
  demonstrator_4:
    alpha: 0.74
    realised_alpha: 0.74
    suboptimal_policy: 0
    episodes: 12
    complete_episode_returns:
    - 558.83
    - 605.18
    - 2941.75
    - 3242.39
    - 382.87
    - 2059.8
    - 587.4
    - 609.26
    - 599.47
    - 3213.14
  demonstrator_5:
    alpha: 0.9
    realised_alpha: 0.9
    suboptimal_policy: 0
    episodes: 10
    complete_episode_returns:
    - 627.99
    - 1036.21
    - 568.62
    - 3260.02
    - 1752.45
    - 1595.05
    - 1154.67
    - 3256.07
recording:
  env_id: Hopper-v5
  samples_per_demonstrator: 5000
  storage: mcap
  seed: 0
  stochastic_actions: true
  mixture: separate
  preset: general
  suboptimal: shared
  policies: bags/policies/Hopper-v5
