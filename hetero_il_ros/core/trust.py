"""How far a Stage 1 result can be trusted: an interval for every α̂, and a verdict with its reasons.

Intervals (nominal `LEVEL`) join three sources of doubt, taking the wider bound of each:
  - sampling: a bootstrap over whole episodes (single samples when there are none) of each
    operator's own labelled scores — episodes, because samples within one are far from independent.
    Its percentiles are taken at the expanded level of Hesterberg (2015), which corrects the plain
    percentile interval's shortfall when there are few groups to resample: an operator of 5
    episodes (a HalfCheetah operator of 5000 samples) has a plain 90 % interval that held its
    mean in 0.80 of 400 simulated operators, the expanded one in 0.87 (tests/test_trust.py). Where
    every episode lies at one end (all π*'s, or none), it is the exact binomial interval instead;
  - the fit: the range of the α̂ that every accepted restart reached, each read in the selected
    restart's orientation — restarts that agree on a wrong answer do not widen it, but restarts
    that disagree show that the data do not settle the answer;
  - the labelling: the fraction of samples labelled optimal (f > 0.5) and the mean posterior that
    a sample is optimal are both consistent estimates of α when f is right; where f is unsure, they
    part, and the truth has so far lain between or near them (a bias the bootstrap cannot see).
A mixture fit's interval then widens by MIXTURE_MARGIN on each side, for an error of that model
none of the three shows, measured on the benchmark's lapsing fleets.
A result is untrusted when any check in `assess` fails, and a fit of the mixture model always is
(MIXTURE_INTERVALS); the reasons say which, in words a user can act on. Untrusted results are still
written and published, marked so everywhere.

Cautions qualify a result, trusted or not, without failing it: what the intervals do not support
though each α̂ stands. One so far: when one value lies inside every operator's interval, nothing in
the recordings tells the operators' expertise apart, so their order is not supported. Fleets whose
operators are equally skilled (α = 0.5 for all, each failing its own way) are estimated right, to
0.004-0.033 on 10 Hopper fleets of 6 x 5000, with intervals that hold the truth; what would be
wrong there is to read a ranking off the α̂. All 10 were cautioned, and none of 10 fleets of the
general levels 0.1-0.9 (bench/stage1_trust.py). The low levels (0.05-0.15) mostly are: 30 of 39
of the fits stored with the benchmarks, whose order is the least reliable too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import TYPE_CHECKING

import numpy as np

from hetero_il_ros.core.alignment import MIN_LABEL_PRECISION, AlignmentStatus
from hetero_il_ros.core.stage1_config import MIN_SHARED_ALPHA

if TYPE_CHECKING:
    from hetero_il_ros.core.dataset import FleetDataset
    from hetero_il_ros.core.em import Stage1Result

LEVEL = 0.9  # nominal coverage of the intervals
BOOTSTRAPS = 400
NORMAL_GROUPS = 1000  # expanded_level: more groups than this take the normal quantile for t's
MAX_WIDTH = 0.3  # an interval wider than this says the data do not pin α down
END_TOLERANCE = 0.005  # an episode scored within this of 1 (or 0) is wholly π*'s (or not) to the bootstrap
MAX_RESTART_SPREAD = 0.15  # accepted restarts further apart than this on one operator disagree
MIN_SAMPLES = 200  # fewer samples from one operator than this cannot support an α̂
# a fleet with a smaller share of its samples called optimal may hold nobody's π*: fleets where no
# operator was ever optimal came out at 0.005-0.037, the lowest levels benchmarked (0.05-0.15) at 0.1
MIN_OPTIMAL_SHARE = 0.05
# the consensus and mixture models take π* for the behaviour operators have in common; shared by only
# two, it may be a failure those two have in common (the same early checkpoint): on fleets of nobody's
# π*, 6 x 5000, the mixture's shared component took part of two operators' failures (a lag and a
# random policy) at α̂ 0.15 each
SHARING_MODELS = ("consensus", "mixture")
MIN_SHARERS = 3
# every α̂ this close to 0 or 1: the labels split the fleet by operator, not inside any operator's
# recordings. Of 1163 fits stored under bench/results, 19 were so; every one was wrong by 0.26-0.63
# or a fleet of nobody's π* (flagged by the share check), and one, a lapsing Swimmer fleet whose
# paper's-model fit had α̂ 0, 0, 1, 1, 1, 1 against 0.10-0.89, was trusted once its expert's random
# queries happened to agree with it; auto does not keep such a fit of the paper's model where the
# consensus fit is not so (em._choose)
ALL_OR_NOTHING = 0.01
# every α̂ at least this: the fit calls next to nothing in the fleet a failure, which is also what a
# classifier that cannot tell the operators apart gives (the consensus model then finds everything
# shared). Of 1506 fits stored under bench/results none was so (6 had every α̂ >= 0.8, all wrong by
# 0.84-0.86); on a small fleet of whole episodes (Walker2d, 6 x 1500, seed 1) the consensus fit put
# every operator at 0.98-1.00 against 0.10-0.90, and its expert's 5 label checks, 4 of them right by
# chance, trusted it (bench/results/issue12/small_separate/)
NONE_FAILS = 0.95
# the mixture model (skill that switches inside episodes) errs in a way no resampling and neither of its
# two fits show: on the bench's lapsing fleets (4 tasks x 5 seeds, 6 x 5000, L = 20) the three sources'
# 90 % intervals held the truth for 83 of 114 operators, and for most they missed, the truth lay just
# outside (23 of the 31 by at most 0.05). So a mixture fit's intervals are widened by MIXTURE_MARGIN
# on each side, the model's own error: 106 of 114 then (bench/mixture_margin.py). Calibrated on three
# tasks and tried on the fourth, the margin that held 90 % of the three was 0.027-0.047 and held 80-100 %
# of the fourth; MIXTURE_MARGIN is the largest of those, rounded up. On 8 fleets it was not chosen on
# (seeds 5 and 6 of every task) it took the intervals from 30 to 42 of 48 operators.
MIXTURE_MARGIN = 0.05
# Its α̂ are still off by 0.066 on average there and 0.104 on those 8 (0.347 on one), so every
# mixture fit stays untrusted. The words say the α̂ may be off, not that the intervals are narrow: a
# fit whose restarts part has intervals too wide to act on as well (a second reason), and both hold.
MIXTURE_INTERVALS = (
    "the mixture model, which scores skill that switches inside episodes, was off by 0.07-0.10 on average on "
    "the benchmark's lapsing fleets (by 0.35 on one), and its intervals are widened by "
    f"{MIXTURE_MARGIN:g} on each side for that error, with which 90 % intervals held the truth for 88-93 % "
    "of operators there; on other fleets they may hold it less often: read α̂ as approximate, or record "
    "episodes in which each operator's skill is steady"
)


@dataclass(frozen=True)
class Trust:
    trusted: bool
    reasons: tuple[str, ...]  # why not; empty when trusted
    low: np.ndarray  # per operator, the interval's bounds
    high: np.ndarray
    cautions: tuple[str, ...] = ()  # what the result does not support though it stands (module docstring)
    margin: float = 0.0  # added to each side of every interval for the model's own error (MIXTURE_MARGIN)

    def summary(self) -> dict:
        return {
            "trusted": self.trusted,
            "reasons": list(self.reasons),
            "cautions": list(self.cautions),
            "level": LEVEL,
            "margin": self.margin,
            "low": self.low.tolist(),
            "high": self.high.tolist(),
        }


def labelling_range(result: Stage1Result) -> tuple[np.ndarray, np.ndarray]:
    """Per operator, the lower and higher of the hard-label fraction and the mean posterior of being optimal."""
    from hetero_il_ros.core.em import e_step

    hard = np.array([float((s > 0.5).mean()) for s in result.scores])
    if result.config.model == "paper":
        soft = e_step(result.scores, result.alpha, "posterior", result.config.alpha_prime)
    else:
        soft = np.array([float(np.mean(s)) for s in result.scores])
    return np.minimum(hard, soft), np.maximum(hard, soft)


def per_sample_expertise(result: Stage1Result) -> list[np.ndarray]:
    """Per sample, what each operator's α̂ is the mean of: the hard E-step's 0/1 labels, else the scores."""
    if result.config.model == "paper" and result.config.e_step == "hard":
        return [(s > 0.5).astype(np.float64) for s in result.scores]
    return [np.asarray(s, np.float64) for s in result.scores]


def t_central(t: float, df: int) -> float:
    """P(|T| <= t) for Student's t with `df` (a positive integer) degrees of freedom, in closed form
    (Abramowitz and Stegun 26.7.3 and 26.7.4): the project needs no statistics library for it."""
    theta = math.atan(t / math.sqrt(df))
    cos2 = math.cos(theta) ** 2
    if df % 2:
        term, series = math.cos(theta), 0.0
        for k in range((df - 1) // 2):
            series += term
            term *= (2 * k + 2) / (2 * k + 3) * cos2
        return 2 / math.pi * (theta + math.sin(theta) * series)
    term, series = 1.0, 0.0
    for k in range(df // 2):
        series += term
        term *= (2 * k + 1) / (2 * k + 2) * cos2
    return math.sin(theta) * series


def expanded_level(groups: int, level: float = LEVEL) -> float:
    """The percentile level at which a bootstrap over `groups` groups covers at about `level`:
    the normal level of sqrt(n / (n - 1)) · t_{n-1}, t_{n-1} Student's quantile at `level`
    (Hesterberg 2015, the expanded percentile interval). Close to `level` for many groups; a single
    group has nothing to expand. Beyond `NORMAL_GROUPS` groups t_{n-1} is the normal quantile to
    within 0.1 %, and the closed form's series would take n / 2 terms."""
    if groups < 2:
        return level
    if groups > NORMAL_GROUPS:
        quantile = NormalDist().inv_cdf((1 + level) / 2)
    else:
        low, quantile = 0.0, 1.0
        while t_central(quantile, groups - 1) < level:
            quantile *= 2.0
        for _ in range(60):  # bisection: t_central rises with t
            mid = (low + quantile) / 2
            low, quantile = (mid, quantile) if t_central(mid, groups - 1) < level else (low, mid)
    return math.erf(math.sqrt(groups / (groups - 1)) * quantile / math.sqrt(2))


def bootstrap_intervals(
    values: list[np.ndarray],
    groups: list[np.ndarray | None],
    level: float = LEVEL,
    seed: int = 0,
    expanded: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile intervals of each operator's mean of `values`, resampling its groups (episodes)
    whole; at the expanded level for its number of groups (`expanded_level`), else at `level`.

    Where every group lies at one end (every episode scored π*'s, or none), every resample does too
    and the percentiles close onto that end, as if n episodes all good proved the operator never
    fails. There the interval is the exact binomial one for n of n (Clopper-Pearson: the share
    tail^(1/n) is the least that makes n good episodes in n at least that likely), n the effective
    number of episodes: 5 good ones leave the skill at [0.55, 1], 1000 single samples at [0.997, 1].
    """
    rng = np.random.default_rng(seed)
    low, high = np.empty(len(values)), np.empty(len(values))
    for i, (v, g) in enumerate(zip(values, groups, strict=True)):
        _, group = np.unique(np.arange(len(v)) if g is None else g, return_inverse=True)
        sums, counts = np.bincount(group, weights=v), np.bincount(group).astype(np.float64)
        ends = _at_one_end(sums / counts)
        if ends is not None:
            bound = ((1 - level) / 2) ** (1 / effective_episodes(counts))  # tail^(1/n)
            low[i], high[i] = (bound, 1.0) if ends == 1 else (0.0, 1.0 - bound)
            continue
        draws = rng.integers(0, len(sums), size=(BOOTSTRAPS, len(sums)))
        means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)
        tail = (1 - (expanded_level(len(sums), level) if expanded else level)) / 2
        low[i], high[i] = np.quantile(means, [tail, 1 - tail])
    return low, high


def effective_episodes(lengths: np.ndarray) -> float:
    """Kish's effective number of episodes, (Σ n_e)² / Σ n_e²: episodes count by their samples, so an
    operator of many short failed episodes and a few long good ones is decided by the long ones."""
    return float(lengths.sum() ** 2 / (lengths**2).sum())


def _at_one_end(group_means: np.ndarray) -> int | None:
    """1 or 0 when every group's mean lies at that end (within END_TOLERANCE), else None."""
    for end in (1, 0):
        if np.all(np.abs(group_means - end) <= END_TOLERANCE):
            return end
    return None


def episode_note(episodes: np.ndarray | None, bootstrap_width: float) -> str:
    """Why an interval is wide when the bootstrap over episodes alone makes it so: how many episodes
    the operator recorded (its skill is known only as well as its episodes sample it); else "".

    The note gives their effective number (`effective_episodes`) when it is well below the count.
    """
    if episodes is None or bootstrap_width <= MAX_WIDTH:
        return ""
    lengths = np.unique(episodes, return_counts=True)[1].astype(np.float64)
    n, effective = len(lengths), effective_episodes(lengths)
    if effective < 0.8 * n:
        return f"{n} episodes, about {effective:.0f} episodes' worth of samples"
    return f"{n} episodes"


def _operators(ids: list[str], notes: list[str]) -> str:
    """'a' (note), 'b' (note) and 'c': the operators a reason names, each with its note."""
    named = [f"{i!r}" + (f" ({note})" if note else "") for i, note in zip(ids, notes, strict=True)]
    return named[0] if len(named) == 1 else ", ".join(named[:-1]) + " and " + named[-1]


def _wide_reason(ids: list[str], intervals: list[str], notes: list[str]) -> str:
    """One reason for every interval too wide to act on, saying what to record where episodes are few."""
    many = len(ids) > 1
    joined = _operators(ids, [f"{iv}; {n}" if n else iv for iv, n in zip(intervals, notes, strict=True)])
    reason = f"the interval{'s' if many else ''} of {joined} {'are' if many else 'is'} too wide to act on"
    if any(notes):
        counted = "the operators with an episode count" if many else "it"
        reason += f": {counted} recorded too few episodes to pin their skill down; record more episodes of them"
    return reason


def common_range(low: np.ndarray, high: np.ndarray) -> tuple[float, float] | None:
    """The values every interval holds, or None when two of them are apart (or there is one interval)."""
    if len(low) < 2 or float(np.max(low)) > float(np.min(high)):
        return None
    return float(np.max(low)), float(np.min(high))


def order_caution(low: np.ndarray, high: np.ndarray) -> str:
    """'' when some two operators' intervals are apart, else why their order is not supported."""
    common = common_range(low, high)
    if common is None:
        return ""
    return (
        f"every operator's {LEVEL:.0%} interval holds {common[0]:.2f}-{common[1]:.2f}: these recordings do not tell "
        f"the {len(low)} operators' expertise apart, so their order by α̂ is not supported (each α̂ stands within "
        "its interval); more episodes of each narrow the intervals, and operators equally skilled stay together"
    )


def restart_range(result: Stage1Result) -> tuple[np.ndarray, np.ndarray]:
    """Per operator, the lowest and highest α̂ of the accepted restarts, each in the selected one's orientation.

    The consensus model has one classifier, not restarts: its starts of the W search are not
    independent fits, so they add nothing here.
    """
    if result.config.model == "consensus":
        return result.alpha.copy(), result.alpha.copy()
    estimates = []
    for r in result.restarts:
        if r.accepted:
            options = (r.alpha, r.sigma)
            estimates.append(min(options, key=lambda a: float(np.abs(a - result.alpha).sum())))
    if not estimates:
        return result.alpha.copy(), result.alpha.copy()
    stacked = np.vstack(estimates)
    return stacked.min(axis=0), stacked.max(axis=0)


def all_or_nothing(alpha: np.ndarray) -> bool:
    """Every α̂ within ALL_OR_NOTHING of 0 or 1: labels that split the fleet by operator."""
    return bool(np.all(np.minimum(alpha, 1.0 - alpha) <= ALL_OR_NOTHING))


def assess(result: Stage1Result, dataset: FleetDataset, expanded: bool = True, widen: bool = True) -> Trust:
    """The intervals and the verdict (module docstring) for `result` on the fleet it was fitted to;
    `expanded=False` takes the bootstrap's plain percentiles and `widen=False` leaves out a mixture fit's
    MIXTURE_MARGIN (bench/stage1.py compares each with the default)."""
    values = per_sample_expertise(result)
    groups = [d.episodes for d in dataset]
    boot_low, boot_high = bootstrap_intervals(values, groups, seed=result.config.seed, expanded=expanded)
    fit_low, fit_high = restart_range(result)
    label_low, label_high = labelling_range(result)
    margin = MIXTURE_MARGIN if widen and result.config.model == "mixture" else 0.0  # the model's error (MIXTURE_MARGIN)
    low = np.clip(np.minimum.reduce([boot_low, fit_low, label_low]) - margin, 0.0, 1.0)
    high = np.clip(np.maximum.reduce([boot_high, fit_high, label_high]) + margin, 0.0, 1.0)
    reasons = []
    if result.alignment.status == AlignmentStatus.INCONSISTENT:
        reasons.append("the expert's answers contradict the labels: which samples are optimal is in doubt")
    checked = result.alignment.label_precision
    if checked is not None and checked[0] < MIN_LABEL_PRECISION:
        reasons.append(
            f"of {checked[1]} samples drawn at random from those called optimal, the expert judged about "
            f"{checked[0]:.0%} truly optimal (fewer than {MIN_LABEL_PRECISION:.0%}): f calls many failures optimal, "
            "so α̂ overstates the operators who fail that way; check the answers, ask more label checks "
            "(--label-checks), or score with --model mixture or --model consensus"
        )
    advice = result.pooling_advice()
    if advice and result.pooled:
        reasons.append(advice)
    spread = fit_high - fit_low
    split = np.flatnonzero(spread > MAX_RESTART_SPREAD)
    if len(split):
        named = _operators([result.ids[i] for i in split], [f"by {spread[i]:.2f}" for i in split])
        reasons.append(
            f"restarts that passed every check disagree on {named}: "
            "the recordings do not settle their expertise (more restarts, more data, or more alignment queries)"
        )
    wide = np.flatnonzero((high - low) > MAX_WIDTH)
    if len(wide):
        reasons.append(
            _wide_reason(
                [result.ids[i] for i in wide],
                [f"{low[i]:.2f}-{high[i]:.2f}" for i in wide],
                [episode_note(dataset.demonstrations[i].episodes, boot_high[i] - boot_low[i]) for i in wide],
            )
        )
    sharers = [result.ids[i] for i in np.flatnonzero(result.alpha >= MIN_SHARED_ALPHA)]
    if result.config.model in SHARING_MODELS and 0 < len(sharers) < MIN_SHARERS:  # none: the share check says
        many = len(sharers) > 1
        reasons.append(
            f"only {len(sharers)} operator{'s' if many else ''} ({_operators(sharers, [''] * len(sharers))}) "
            f"share{'' if many else 's'} the behaviour called optimal (α̂ >= {MIN_SHARED_ALPHA:g}): "
            f"the {result.config.model} model takes π* for what operators have in common, and a failure two "
            "operators share (the same early checkpoint, say) looks the same to it; record known-good "
            "demonstrations or ask more alignment queries"
        )
    if all_or_nothing(result.alpha):
        reasons.append(
            f"every operator's α̂ is 0 or 1 (within {ALL_OR_NOTHING:g}): the labels split the fleet by operator, "
            "not by behaviour inside each operator's recordings, which is also what a fit that learned who "
            "recorded each sample gives; imperfect operators are rarely all-or-nothing: check a few episodes of "
            "each, or score with --model consensus (operators who fail each their own way) or --model mixture "
            "(skill that lapses inside episodes)"
        )
    elif np.all(result.alpha >= NONE_FAILS):
        reasons.append(
            f"every operator's α̂ is at least {NONE_FAILS:g}: next to nothing in the fleet is called a failure, "
            "which is also what a fit that cannot tell the operators apart gives; if the operators are all "
            "experts there is little to curate, and if not, check a few episodes of each, record more "
            "episodes, or score with another --model"
        )
    if result.config.model == "mixture":
        reasons.append(MIXTURE_INTERVALS)
    share = float(np.dot(result.alpha, dataset.sizes) / dataset.sizes.sum())
    if share < MIN_OPTIMAL_SHARE:
        reasons.append(
            f"only {share:.1%} of the fleet's samples are called optimal (fewer than {MIN_OPTIMAL_SHARE:.0%}): "
            "these recordings may hold no operator's π* at all; record some known-good demonstrations"
        )
    for i in np.flatnonzero(dataset.sizes < MIN_SAMPLES):
        reasons.append(f"{result.ids[i]!r} has only {dataset.sizes[i]} samples (fewer than {MIN_SAMPLES})")
    cautions = tuple(c for c in [order_caution(low, high)] if c)
    return Trust(not reasons, tuple(dict.fromkeys(reasons)), low, high, cautions, margin)
