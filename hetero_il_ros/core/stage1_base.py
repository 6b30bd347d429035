"""What every Stage 1 model builds on: the result types, the acceptance checks, the classifier and
its minibatch pass.

The paper's EM (core/em.py) and the consensus model (core/stage1_consensus.py) both train copies of
one classifier and report each copy as a RestartResult accepted or not by the same checks; keeping
those pieces here lets either model module use them without importing the other.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from hetero_il_ros.core.alignment import (
    AlignmentOutcome,
    AlignmentQuery,
    AlignmentStatus,
    contested_queries,
    reread,
    select_queries,
)
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.errors import NotIdentifiableError
from hetero_il_ros.core.precision import training_precision
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage1_config import Stage1Config

SHARED_OPTIMUM_MODELS = ("consensus", "mixture")  # π* is what the operators share: nothing to flip to


@dataclass(frozen=True)
class Stage1Progress:
    restart: int  # 0-based
    restarts: int
    epoch: int  # 1-based, within the restart
    epochs: int
    loss: float
    alpha: np.ndarray
    dispersion: float
    eta_s: float
    model: str  # which model this epoch trains (auto trains the paper's restarts and the consensus folds)


@dataclass
class RestartResult:
    restart: int
    seed: int
    alpha_init: np.ndarray
    alpha: np.ndarray
    loss_curve: list[float]
    alpha_trajectory: list[list[float]]
    dispersion: float
    accepted: bool
    reason: str
    seconds: float
    heldout_gain: float  # nats per held-out sample gained over predicting by the priors (nan: no holdout)
    heldout_t: float  # that gain in standard errors
    state_dict: dict[str, torch.Tensor] = field(repr=False)
    sigma: np.ndarray | None = None  # components: each demonstrator's share of the shared suboptimal component

    def __post_init__(self) -> None:
        self.alpha_init, self.alpha = np.asarray(self.alpha_init, float), np.asarray(self.alpha, float)
        self.sigma = 1.0 - self.alpha if self.sigma is None else np.asarray(self.sigma, float)

    def summary(self) -> dict:
        """Diagnostics as plain JSON-able values (no weights)."""
        return {
            "restart": self.restart,
            "seed": self.seed,
            "alpha_init": self.alpha_init.tolist(),
            "alpha": self.alpha.tolist(),
            "sigma": self.sigma.tolist(),
            "loss_curve": self.loss_curve,
            "alpha_trajectory": self.alpha_trajectory,
            "dispersion": self.dispersion,
            "accepted": self.accepted,
            "reason": self.reason,
            "seconds": self.seconds,
            "heldout_gain": self.heldout_gain,
            "heldout_t": self.heldout_t,
        }


@dataclass
class Rival:
    """Another fit of the same fleet, for the expert's answers to weigh against it operator by operator
    (core/rival.py): auto's mixture fit beside a consensus or paper fit it cannot trust, or the mixture model's
    cross-fitted fit beside the fit it kept."""

    names: tuple[str, str]  # what the record, the report and the messages call the fit and its rival
    alpha: np.ndarray
    scores: list[np.ndarray]
    # the rival as a whole result when it is another model's fit (its f, settings and restarts are then
    # what a result taking it over carries); None when it is another fit of the fit's own model
    result: Stage1Result | None = None


@dataclass
class Stage1Result:
    ids: list[str]
    alpha: np.ndarray  # aligned with ids, after the alignment criterion
    model: ScoringModel
    scores: list[np.ndarray]  # each accepted sample's optimality: f, pooled over its episode if `pooled`
    restarts: list[RestartResult]
    selected: int
    alignment: AlignmentOutcome
    config: Stage1Config
    timing: dict[str, float]
    dropped: dict[str, int]
    pooled: bool = False  # scores and E-steps pooled f over episodes
    homogeneity: float | None = None  # nats/sample for whole-episode skill over per-sample (pooling.py)
    model_choice: dict | None = None  # model "auto": which model was kept, and the evidence
    sigma: np.ndarray | None = None  # the alternative's share per demonstrator (paper: 1 - alpha)
    alt_scores: list[np.ndarray] | None = None  # each sample's posterior of that alternative
    # auto: the fit this one replaced (the consensus fit, by the mixture), which the expert's answers
    # can bring back (`aligned`); in memory only, never saved
    replaced: Stage1Result | None = field(default=None, repr=False)
    # another fit of the same fleet whose labels the alignment query contests operator by operator
    # (core/rival.py); in memory only
    rival: Rival | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.sigma is None:
            self.sigma = 1.0 - self.alpha
        if self.alt_scores is None:
            self.alt_scores = [1.0 - s for s in self.scores]

    def alignment_queries(self, dataset: FleetDataset, n: int | None = None) -> list[AlignmentQuery]:
        """The samples to show an expert; seeded by the run's seed so a rerun asks the same ones."""
        n = self.config.n_queries if n is None else n
        rng = np.random.default_rng(self.config.seed)
        queries = select_queries(dataset, self.scores, n, rng, self.config.label_checks)
        if self.rival is None:
            return queries
        own, rival = (self.alpha, self.scores), (self.rival.alpha, self.rival.scores)
        return queries + contested_queries(dataset, own, rival, rng, queries)

    def apply_alignment(self, outcome: AlignmentOutcome) -> None:
        """Record the expert's verdict; on a majority inversion what was called optimal trades places with
        its alternative (the paper's model: alpha -> 1 - alpha, f -> 1 - f) in f, alpha and every score."""
        if outcome.flipped and self.config.model in SHARED_OPTIMUM_MODELS:
            # π* is what the operators share: there is no alternative to call optimal instead
            outcome = AlignmentOutcome(AlignmentStatus.INCONSISTENT, outcome.queries, outcome.label_correct)
        if outcome.flipped:
            self.model.flip()
            self.alpha, self.sigma = self.sigma, self.alpha
            self.scores, self.alt_scores = self.alt_scores, self.scores
        self.alignment = outcome

    def aligned(self, outcome: AlignmentOutcome, dataset: FleetDataset) -> Stage1Result:
        """This result with the expert's verdict applied; or the fit it replaced, with the same answers
        read for its labels, when the answers do not verify this one and label more of the asked
        samples right under the other; or, given a rival fit, each contested operator's α̂ and scores
        weighed between the two fits by its answers (core/rival.py).

        Measured (bench/stage1.py, lapses, 20 fleets): on 5 of them the mixture fit called failures
        optimal (precision 0.16-0.28), the five answers contradicted it and favoured the consensus
        fit it replaced, and keeping that fit cut the mean α error of those 5 from 0.39 to 0.24.
        """
        other = self.replaced
        if other is not None and outcome.answered and outcome.status != AlignmentStatus.VERIFIED:
            reread_outcome = reread(outcome, other.ids, other.scores)
            (right, n), (other_right, _) = outcome.votes, reread_outcome.votes
            if other_right > right:
                other.model_choice = {
                    **(self.model_choice or {}),
                    "chosen": other.config.model,
                    "reason": (
                        f"the expert's answers contradict the {self.config.model} fit ({right}/{n} labels right) "
                        f"and agree more with the {other.config.model} fit it replaced ({other_right}/{n})"
                    ),
                }
                other.timing = self.timing  # the run's, which trained both
                other.apply_alignment(reread_outcome)
                return other
        self.apply_alignment(outcome)
        if self.rival is not None and outcome.answered:
            from hetero_il_ros.core.rival import weigh_per_operator  # it builds results of this module

            return weigh_per_operator(self, self.rival, dataset)
        return self

    def pooling_advice(self) -> str | None:
        """A warning when the recordings contradict the pooling choice (homogeneity evidence), else None."""
        h = self.homogeneity
        if h is None:
            return None
        if self.pooled and h < 0:
            return (
                f"skill looks mixed inside episodes: scoring each sample apart explains the recordings better "
                f"by {-h:.3f} nats/sample, so pooling over episodes may bias the expertise; if operators change "
                "skill within an episode, rerun with model = mixture (or pool = sample)"
            )
        if not self.pooled and h > 0:
            return (
                f"skill looks constant within episodes (by {h:.3f} nats/sample): pool = episode would label "
                "ambiguous samples by their episode and estimate expertise more accurately"
            )
        return None

    def expertise(self) -> dict[str, float]:
        return dict(zip(self.ids, map(float, self.alpha), strict=False))

    def metadata(self) -> dict:
        """What a saved model needs beside its weights to be interpreted and trusted."""
        return {
            "demonstrators": self.ids,
            "alpha": self.alpha.tolist(),
            "model": self.config.model,
            "model_choice": self.model_choice,
            "alternative_share": self.sigma.tolist(),
            "alpha_prime": self.config.alpha_prime,
            "e_step": self.config.e_step,
            "pooled": self.pooled,
            "homogeneity": self.homogeneity,
            "selected_restart": self.selected,
            "alignment": self.alignment.status,
            # the queries as asked (scores and labels before any flip) and the answers given
            "alignment_queries": [
                {
                    "demonstrator_id": q.demonstrator_id,
                    "index": int(q.index),
                    "score": float(q.score),
                    "predicted_optimal": bool(q.predicted_optimal),
                    "represents": float(q.represents),
                    "contested": q.contested,
                }
                for q in self.alignment.queries
            ],
            "alignment_answers": [bool(a) for a in self.alignment.label_correct],
            "config": asdict(self.config),
            "restarts": [r.summary() for r in self.restarts],
            "timing": self.timing,
            "dropped_nonfinite": self.dropped,
        }


def accepted_restarts(results: list[RestartResult]) -> list[RestartResult]:
    """The restarts that passed both checks; NotIdentifiableError, with every restart's reason, when none did."""
    accepted = [res for res in results if res.accepted]
    if not accepted:
        details = "; ".join(f"restart {res.restart}: {res.reason}" for res in results)
        raise NotIdentifiableError(
            f"all {len(results)} EM restarts failed: their expertise estimates collapsed or f predicted nothing "
            f"on held-out samples ({details}). The fleet looks homogeneous: with every operator equally "
            "skilled, expertise is not identifiable. Add demonstrators of visibly different skill, or lower "
            "dispersion_eps / min_heldout_t (hetero-il --dispersion-eps / --min-heldout-t, or the scorer's "
            "parameters of those names) if small differences are expected."
        )
    return accepted


def new_classifier(dataset: FleetDataset, x: np.ndarray | None, config: Stage1Config) -> ScoringModel:
    """An untrained f of the configured model, normalised to the fleet's features `x`, on the configured
    device; `x` None for an f whose trained weights (normalisation buffers included) are loaded next."""
    outputs = {"paper": 1, "components": len(dataset) + 2, "consensus": len(dataset), "mixture": 1}[config.model]
    head = "paper" if config.model == "mixture" else config.model  # the mixture's f is a one-logit classifier
    model = ScoringModel(dataset.state_dim, dataset.action_dim, config.hidden, outputs, head)
    if x is not None:
        model.set_normalisation(x)
    return model.to(config.device)


def episode_groups(demo, min_groups: int) -> tuple[np.ndarray, int]:
    """Each sample's group and the number of groups: its episode, or the sample itself when the
    demonstrator recorded no episodes or fewer than `min_groups` (too few to cut whole)."""
    groups = np.asarray(demo.episodes) if demo.episodes is not None else np.arange(len(demo))
    _, group = np.unique(groups, return_inverse=True)
    n_groups = int(group.max()) + 1
    if n_groups < min_groups:
        return np.arange(len(demo)), len(demo)
    return group, n_groups


def acceptance(checks: list[tuple[bool, str]]) -> tuple[bool, str]:
    """(all checks passed, each check's text marked ok / FAILED): a restart's verdict as it is reported."""
    return all(ok for ok, _ in checks), "; ".join(("ok: " if ok else "FAILED: ") + text for ok, text in checks)


def dispersion_check(alpha: np.ndarray, config: Stage1Config) -> tuple[bool, str]:
    """The paper's dispersion criterion: estimates that collapsed onto one value identify nothing."""
    dispersion = float(np.var(alpha))
    return dispersion > config.dispersion_eps, f"Var(alpha) = {dispersion:.3g} vs eps = {config.dispersion_eps:g}"


def heldout_check(gain: float, t_stat: float, config: Stage1Config) -> tuple[bool, str]:
    """A model that does not predict who recorded held-out samples better than the priors learnt nothing."""
    text = f"held-out gain {gain:.2e} nats/sample, t = {t_stat:.1f} vs {config.min_heldout_t:g}"
    return t_stat > config.min_heldout_t, text


def train_epoch(
    model: ScoringModel,
    opt: torch.optim.Optimizer,
    x: torch.Tensor,
    z: torch.Tensor,
    config: Stage1Config,
    gen: torch.Generator,
    loss_of: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
) -> float:
    """One pass of minibatch descent on `loss_of(x_batch, z_batch)` in a seeded order; returns the mean loss.

    Samples stay where they are (host memory, or a memmap) and only one minibatch at a time
    moves to the device, so the fleet's size is bounded by host memory, not the device's.
    """
    model.train()
    perm = torch.randperm(len(x), generator=gen)
    total = 0.0
    for start in range(0, len(perm), config.batch_size):
        idx = perm[start : start + config.batch_size]
        with training_precision(config.precision, config.device):
            loss = loss_of(x[idx].to(config.device), z[idx].to(config.device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        total += loss.item() * len(idx)
    return total / len(perm)


@dataclass
class Plan:
    """One model's training as independent jobs, and how to make a Stage1Result of their outputs.

    A job is `fn(*job, report)`, reporting each epoch as (unit, epoch, loss[, alpha]);
    `finish(outputs, train_s)` builds the result or raises NotIdentifiableError. Plans let the
    fit run several models' jobs in one pool of workers.
    """

    name: str
    fn: Callable
    jobs: list[tuple]
    finish: Callable[[list, float], Stage1Result]
    units: int  # the restarts or folds the model has, as progress reports count them (cached ones too)
    job_fits: tuple[int, ...] | None = None  # units each job trains in turn, each reporting its epochs (None: one)

    @property
    def fits(self) -> int:
        """Units the jobs train, all told (cached restarts are not jobs)."""
        return len(self.jobs) if self.job_fits is None else sum(self.job_fits)


def tagged_job(which: int, fn: Callable, job: tuple, report: Callable) -> object:
    """`fn(*job)` with its reports tagged by the plan they belong to (a job of core/workers.py)."""
    return fn(*job, lambda event: report((which, event)))
