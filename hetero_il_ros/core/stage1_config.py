"""Stage 1's settings and their checks, apart from em.py so that reading or declaring them imports no torch."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from hetero_il_ros.core.alignment import MAX_QUERY_SAMPLES
from hetero_il_ros.core.pooling import POOLS
from hetero_il_ros.core.precision import check_precision

E_STEPS = ("hard", "soft", "posterior", "hybrid")
# the paper's T | core/components.py | core/consensus.py | core/mixture.py | auto: paper or consensus,
# whichever fits, and the mixture where skill switches inside episodes (fit_stage1)
MODELS = ("paper", "components", "consensus", "mixture", "auto")
CONSENSUS_FOLDS = 3  # copies of the consensus model's classifier, each scoring the fold it did not see
MIXTURE_FITS = 2  # the mixture model's flat start, then a start from its posteriors (core/stage1_mixture.py)
# nats/sample against whole-episode skill (pooling.homogeneity_evidence) beyond which skill is taken to
# switch inside episodes: auto fits the mixture (em._lapses), the consensus model averages its pooled evidence
LAPSE_EVIDENCE = 0.1
MIN_SHARED_ALPHA = 0.02  # an operator with a smaller share of π* steps is not counted as sharing it


@dataclass(frozen=True)
class Stage1Config:
    """Defaults are the paper's Table 13 unless a measurement in BENCHMARKS.md says otherwise."""

    hidden: tuple[int, ...] = (256, 256)  # MLP widths of f
    lr: float = 1e-4  # Adam learning rate
    batch_size: int = 1000
    epochs: int = 50  # M-step epochs per restart
    e_step_every: int = 5  # epochs between E-steps
    restarts: int = 5  # R random initialisations
    alpha_init: tuple[float, float] = (0.1, 0.9)  # alpha ~ U(low, high) at each restart
    alpha_prime: float = 0.5  # a' of Eq. 5: expected expertise where f is deployed
    dispersion_eps: float = 5e-4  # a restart is kept only if Var(alpha) > eps
    model: str = "auto"  # auto | paper: Eq. 5's T | consensus | mixture | components (MODELS)
    occam: float = 0.1  # components: weight of the preference for components every operator shares
    e_step: str = "hard"  # paper: hard | soft | posterior | hybrid (components: always the posterior mean)
    posterior_steps: int = 3  # hybrid: how many final E-steps use the posterior rule
    pool: str = "episode"  # sample (the paper's) | episode: pool f's log-odds over each episode
    pool_steps: int = 2  # episode: how many final E-steps pool (pooling a barely trained f collapses alpha)
    holdout: float = 0.1  # fraction of each demonstrator held out to test that f predicts anything
    min_heldout_t: float = 2.0  # a restart must beat the priors on held-out data by this many std errors
    n_queries: int = 5  # alignment queries asked of the expert
    # with each alignment query, samples drawn at random from each label for the expert to check: the
    # labels' precision, which the orientation vote's confident samples do not show (core/alignment.py)
    label_checks: int = 5
    seed: int = 0
    device: str = "cpu"
    precision: str = "auto"  # training steps' arithmetic: auto | float32 | bfloat16 (core/precision.py)
    workers: int = 0  # restarts run side by side in this many processes (0: one per core, 1: here, in turn)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.occam < 0:
            raise ValueError(f"occam must be >= 0, got {self.occam}")
        if self.e_step not in E_STEPS:
            raise ValueError(f"e_step must be one of {E_STEPS}, got {self.e_step!r}")
        if self.pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {self.pool!r}")
        check_precision(self.precision)
        if not 0 <= self.label_checks <= MAX_QUERY_SAMPLES:  # here, not after the fit, when the query is made
            raise ValueError(f"label_checks must lie in 0..{MAX_QUERY_SAMPLES} (0: none), got {self.label_checks}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0 (0: one per core), got {self.workers}")
        if min(self.restarts, self.epochs, self.e_step_every, self.batch_size, self.pool_steps) < 1:
            raise ValueError("restarts, epochs, e_step_every, batch_size and pool_steps must all be >= 1")
        if not 0.0 <= self.holdout < 0.5:
            raise ValueError(f"holdout must lie in [0, 0.5), got {self.holdout}")
        if not 0.0 < self.alpha_prime < 1.0:
            raise ValueError(f"alpha_prime must lie in (0, 1), got {self.alpha_prime}")
        if self.device.startswith("cuda") and not _cuda_available():
            raise ValueError(f"device {self.device!r} requested but this machine has no CUDA device; use 'cpu'")

    def total_epochs(self) -> int:
        """Training epochs a fit runs (for progress bars): restarts, classifier folds, or both for auto."""
        per_model = {"consensus": CONSENSUS_FOLDS, "mixture": MIXTURE_FITS, "auto": self.restarts + CONSENSUS_FOLDS}
        return per_model.get(self.model, self.restarts) * self.epochs

    def fingerprint_fields(self) -> dict:
        """What determines a restart's outcome (not how many restarts, where, or the queries)."""
        d = asdict(self)
        for k in ("restarts", "device", "n_queries", "label_checks", "workers"):
            d.pop(k)
        return d


def _cuda_available() -> bool:
    import torch  # only for a CUDA device: the CPU path declares and checks settings without torch

    return torch.cuda.is_available()
