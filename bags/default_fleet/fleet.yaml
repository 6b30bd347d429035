demonstrators:
  demonstrator_0: demonstrator_0
  demonstrator_1: demonstrator_1
  demonstrator_2: demonstrator_2
  demonstrator_3: demonstrator_3
  demonstrator_4: demonstrator_4
  demonstrator_5: demonstrator_5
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
