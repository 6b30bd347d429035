"""Stage 2 settings: one trainer, and every baseline and ablation as a small configuration of it.

The defaults are sized for this project's 2-core CPU machines, not copied from the paper's
Table 13 where that does not fit (each departure says why):

  env_steps 5000 per iteration (Table 13: 15k). SAC runs at ~70 env steps/s here, so 15k steps
    are ~4 min per iteration and the ~150k steps a run can afford would be 10 iterations — too
    few for the early-stop rule (it needs p + 1 = 6 iterations to fire) to act. 5k gives 30.
  f_steps 200 Adam updates per iteration (Table 13: "500 epochs"). Read as full passes over D
    (30k samples / 1024) that is 15k updates, minutes per iteration and more than the policy
    gets; read as updates it is one per 30 env steps, i.e. ~170 at 5k steps. 200 keeps that
    ratio and costs ~3 s in float32, ~1.1 s in bfloat16 where the CPU has it (f_precision).
  SAC batch 256, lr 3e-4 (SB3 defaults; Table 13: 1024, 2e-3, which runs at ~25 steps/s here,
    a third of the defaults' speed).
  train_freq 2 (SB3: 1): one gradient step per two env steps. Plain SAC on Hopper ran 1.9x the
    env steps/s, reached a return of 1000 in 18 min where SB3's setting stayed below 500 in 25,
    with a similar return per env step (one seed; `bench/sac_settings.py` screens such settings).
  learning_starts 1000 (Table 13: 100): the random warm-up is also the first D_π the agent-
    matching penalty sees, and 100 samples is a thin first agent set.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from hetero_il_ros.core.pooling import POOLS
from hetero_il_ros.core.precision import check_precision

REWARD_MODELS = ("scoring", "gail", "none")
DEMO_SETS = ("d_opt", "all", "oracle_optimal")
DEMO_WEIGHTS = ("uniform", "wgail")


@dataclass(frozen=True)
class SACConfig:
    """Hyper-parameters of stable-baselines3's SAC (everything else is SB3's default)."""

    learning_rate: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 1_000_000  # Table 13; nothing is evicted within this project's budgets
    learning_starts: int = 1000  # uniformly random warm-up steps, collected before iteration 1's f update
    train_freq: int = 2  # one gradient step per 2 env steps (SB3: 1): the module docstring says why
    gradient_steps: int = 1
    gamma: float = 0.99
    net_arch: tuple[int, int] = (256, 256)  # two layers: the snapshot format of core.demonstrators
    # Q networks. 2: SAC's twin critics, the min of both everywhere. More: REDQ's ensemble (Chen et al.
    # 2021), the target the min of a random pair per update and the actor's objective the ensemble mean
    # (learner.Stage2SAC), which lets more updates per env step fit without the twin min's growing bias.
    n_critics: int = 2

    def __post_init__(self) -> None:
        if len(self.net_arch) != 2:
            raise ValueError(f"net_arch must have two hidden layers (DemonstratorPolicy's layout), got {self.net_arch}")
        if self.n_critics < 2:
            raise ValueError(f"n_critics must be at least 2 (SAC's twin critics), got {self.n_critics}")

    def kwargs(self) -> dict:
        """Keyword arguments for `stable_baselines3.SAC`."""
        d = asdict(self)
        d["policy_kwargs"] = {"net_arch": list(d.pop("net_arch")), "n_critics": d.pop("n_critics")}
        return d


@dataclass(frozen=True)
class Stage2Config:
    """What to learn from, how f is refined, and the per-iteration budget.

    reward_model  scoring: f starts from the Stage 1 model; its demonstration term is the
                  surrogate loss with T over all of D (Eq. 6 with the Stage 1 α̂).
                  gail:    f is a fresh discriminator (same MLP) pushed to 1 on the positive set.
                  none:    behaviour cloning of the positive set; no reward, no env steps to learn.
    demos         the positive set: d_opt (top-k of f, Algorithm 2), all of D, or oracle_optimal
                  (the truly optimal samples: reads ground truth, for oracle baselines only).
    relabel, early_stop   Algorithm 2 lines 7-8; they act only on demos = d_opt with a reward.
    standardise_states  the actor and critics see states standardised by D's mean and std (fixed
                  at the start, no labels read), for every method alike (actor.py says why).
    bc_init_steps  SAC's actor starts from behaviour cloning on the positive set, so the policy
                  begins near the demonstrators' best behaviour instead of at random.
    bc_weight     and keeps cloning them inside SAC's actor loss, TD3+BC's way: + w · mean|Q| · MSE
                  (w = 0.4 is TD3+BC's α = 2.5). Without it SAC's untrained critic pulls a cloned
                  actor back to random within the first iteration. With demonstration replay
                  (scoring_rlpd_bc) 1.0: at 0.4 the return on Hopper kept falling back between
                  iterations; at 1.0 it stayed at π*'s level from 66k env steps on.
    demo_ratio    RL methods: this share of every SAC minibatch is the positive set's own
                  transitions (s, a, s'), rewarded by the same learned reward (RLPD's symmetric
                  sampling is 0.5; demo_replay.py). Needs the fleet's episode and step numbers.
    demo_terminals  with demo_ratio: an episode that ended before the task's time limit, with
                  another recorded after it, ended by termination, and its last row is a terminal
                  transition in the replay (demo_replay.terminated_rows); off: no demonstration
                  transition is terminal, as a recording does not say why an episode ended. Off
                  by default: a Walker2d fleet holds about 100 such rows in 30,000, and two seeds
                  gave 1.13 / 0.99 of π* with them against 1.10 / 1.21 without.
    f_precision   the arithmetic of f's updates (core/precision.py): auto is bfloat16 where the CPU
                  computes it natively, which cut an iteration's f updates and relabelling from 3.1 s
                  to 1.8 s on Hopper and moved f by 2e-4 against float32's 0.28 (tests/test_precision.py).
    critic_layer_norm  SAC's critics with LayerNorm after each hidden layer (critics.py), which keeps
                  Q bounded on the actions demonstration replay shows the critic but the agent never takes.
    actor_average  the policy evaluated, checkpointed and handed out is an exponential moving average
                  of the actor's parameters at this rate per actor update (averaging.py); 0: the live
                  actor. Learning is unchanged, and each iteration's record also has the live actor's
                  return (eval_return_live). Off by default: it helped behaviour cloning on Hopper's
                  low levels, hurt it on Hopper general and Walker2d, and did not help SAC
                  (averaging.py has the figures).
    """

    reward_model: str = "scoring"
    demos: str = "d_opt"
    relabel: bool = True
    early_stop: bool = True
    demo_weights: str = "uniform"  # wgail: positives sampled by WGAIL's importance weights
    top_k: float | None = None  # fraction of D kept in D_opt; None: the mean of α̂ (the paper's choice)
    pool: str = "episode"  # D_opt ranks f pooled over each demonstration episode (core/pooling.py), or per sample
    delta: int = 30  # δ: D_opt counts as stable when fewer samples than this changed (Table 13)
    patience: int = 5  # p: stable for this many consecutive iterations -> D_opt frozen (Table 13)
    env_steps: int = 5000  # SAC env steps per iteration (see the module docstring)
    f_steps: int = 200  # Adam updates of f per iteration (see the module docstring)
    f_batch: int = 1024  # per term of Eq. 8 (Table 13)
    f_lr: float = 1e-4  # Table 13
    f_precision: str = "auto"  # f's training steps: auto | float32 | bfloat16 (core/precision.py)
    f_hidden: tuple[int, ...] = (256, 256)  # only for a fresh discriminator (gail); scoring keeps Stage 1's
    agent_window: int | None = None  # most recent agent samples the penalty sees; None: env_steps
    agent_weight: float = 1.0  # weight of the agent-matching penalty in Eq. 8
    mixup_weight: float = 1.0  # weight of the mixup term in Eq. 8
    alpha_prime: float = 0.5  # a' of T; must match the Stage 1 fit
    log_f_floor: float = 1e-6  # reward = log(max(f, floor)): finite (>= -13.8) when f underflows to 0
    shift_reward: bool = True  # minus log(floor), so reward >= 0 and falling early never pays (reward.py)
    wgail_beta: float = 1.0  # β of WGAIL's weight (f/(1-f) · π(a|s))^(1/(β+1))
    wgail_weight_iterations: int = 5  # WGAIL's early stop: weights re-estimated only this many times
    bc_steps: int = 1000  # behaviour cloning: actor updates per iteration
    bc_batch: int = 256
    bc_init_steps: int = 0  # RL methods: actor updates of behaviour cloning on the positive set before SAC starts
    bc_weight: float = 0.0  # RL methods: + bc_weight · mean|Q| · MSE on the positives in SAC's actor loss (learner.py)
    demo_ratio: float = 0.0  # RL methods: share of each SAC minibatch drawn from the positives' transitions
    critic_layer_norm: bool = False  # RL methods: LayerNorm critics (critics.py)
    demo_terminals: bool = False  # with demo_ratio: early episode ends read as terminations (see above)
    standardise_states: bool = True
    actor_average: float = 0.0
    eval_episodes: int = 5  # deterministic episodes on the true reward after every iteration
    sac: SACConfig = field(default_factory=SACConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        def check(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(message)

        check(self.reward_model in REWARD_MODELS, f"reward_model must be one of {REWARD_MODELS}")
        check(self.demos in DEMO_SETS, f"demos must be one of {DEMO_SETS}")
        check(self.demo_weights in DEMO_WEIGHTS, f"demo_weights must be one of {DEMO_WEIGHTS}")
        check(
            self.demos != "d_opt" or self.reward_model in ("scoring", "none"),
            "demos='d_opt' needs reward_model='scoring' or 'none': D_opt is selected by the Stage 1 model",
        )
        check(self.bc_init_steps >= 0 and self.bc_weight >= 0, "bc_init_steps and bc_weight must be >= 0")
        check(
            (self.bc_init_steps == 0 and self.bc_weight == 0) or self.learns_from_reward,
            "bc_init_steps and bc_weight are for RL methods (BC is all BC)",
        )
        check(self.demo_weights == "uniform" or self.reward_model == "gail", "WGAIL weights need reward_model='gail'")
        check(0.0 <= self.demo_ratio < 1.0, f"demo_ratio must lie in [0, 1), got {self.demo_ratio}")
        check(
            not self.demo_terminals or self.demo_ratio > 0, "demo_terminals shape demonstration replay: set demo_ratio"
        )
        check(
            (self.demo_ratio == 0 and not self.critic_layer_norm) or self.learns_from_reward,
            "demo_ratio and critic_layer_norm shape SAC: they need a reward model",
        )
        check(0.0 <= self.actor_average < 1.0, f"actor_average must lie in [0, 1), got {self.actor_average}")
        check(self.pool in POOLS, f"pool must be one of {POOLS}, got {self.pool!r}")
        check_precision(self.f_precision, "f_precision")
        check(self.top_k is None or 0.0 < self.top_k <= 1.0, f"top_k must lie in (0, 1], got {self.top_k}")
        budgets = (self.env_steps, self.f_steps, self.f_batch, self.bc_steps, self.bc_batch, self.eval_episodes)
        check(min(budgets) >= 1, "budgets and batch sizes must be >= 1")
        check(self.delta >= 0 and self.patience >= 1, "delta must be >= 0 and patience >= 1")
        check(0.0 < self.log_f_floor < 1.0, "log_f_floor must lie in (0, 1)")

    @property
    def uses_ground_truth(self) -> bool:
        return self.demos == "oracle_optimal"

    @property
    def learns_from_reward(self) -> bool:
        return self.reward_model != "none"

    @property
    def selects_d_opt(self) -> bool:
        return self.demos == "d_opt"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Stage2Config:
        """Inverse of `to_dict` (JSON turns tuples into lists)."""
        d = dict(d)
        sac = d.pop("sac")
        sac = SACConfig(**{**sac, "net_arch": tuple(sac["net_arch"])})
        return cls(**{**d, "f_hidden": tuple(d["f_hidden"]), "sac": sac})


# Names that read ground truth end in "_oracle": they are upper bounds, not methods one can deploy.
METHODS: dict[str, Stage2Config] = {
    "scoring": Stage2Config(),  # ours: Algorithm 2
    "scoring_no_relabel": Stage2Config(relabel=False),  # D_opt stays {f > 0.5} of Stage 1 (Sec. 4.5)
    "scoring_no_early_stop": Stage2Config(early_stop=False),  # D_opt relabelled every iteration (Sec. 4.5)
    "scoring_per_sample": Stage2Config(pool="sample"),  # D_opt ranks f sample by sample (the paper's)
    "scoring_opt_known_oracle": Stage2Config(demos="oracle_optimal"),  # App. C.2 "Scoring opt. known"
    "gail": Stage2Config(reward_model="gail", demos="all"),
    "gail_os_oracle": Stage2Config(reward_model="gail", demos="oracle_optimal"),  # Sec. 4.2 "GAIL o.s."
    "wgail": Stage2Config(reward_model="gail", demos="all", demo_weights="wgail"),
    "bc": Stage2Config(reward_model="none", demos="all"),
    "bc_d_opt": Stage2Config(reward_model="none"),  # BC on Stage 1's D_opt (never relabelled: f is not refined)
    "scoring_bc_init": Stage2Config(bc_init_steps=5000),  # the actor first cloned on D_opt, then plain SAC
    "scoring_bc": Stage2Config(bc_init_steps=5000, bc_weight=0.4),  # ours + D_opt cloned throughout (TD3+BC)
    # ours with D_opt's transitions in half of every minibatch and LayerNorm critics (RLPD's recipe)
    "scoring_rlpd": Stage2Config(demo_ratio=0.5, critic_layer_norm=True),
    "scoring_rlpd_bc_init": Stage2Config(demo_ratio=0.5, critic_layer_norm=True, bc_init_steps=5000),
    # and D_opt cloned inside the actor loss at the weight of mean|Q| (TD3+BC's 0.4 let the return fall back)
    "scoring_rlpd_bc": Stage2Config(demo_ratio=0.5, critic_layer_norm=True, bc_init_steps=5000, bc_weight=1.0),
    # and one SAC update per env step, not one per two: twice the updates, about 1.9x the wall time
    "scoring_rlpd_bc_utd1": Stage2Config(
        demo_ratio=0.5, critic_layer_norm=True, bc_init_steps=5000, bc_weight=1.0, sac=SACConfig(train_freq=1)
    ),
}
