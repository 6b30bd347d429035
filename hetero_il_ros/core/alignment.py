"""The optimality alignment criterion: a few expert answers decide whether f is upside down.

With a' = 0.5 the surrogate likelihood is symmetric under (a, f) -> (1 - a, 1 - f), so no amount
of data tells the two apart; only someone who knows what "good" looks like can. Whoever answers —
a person at a terminal, a ROS service, a simulated oracle — implements `QueryCallback`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from hetero_il_ros.core.dataset import FleetDataset, GroundTruth


@dataclass(frozen=True)
class AlignmentQuery:
    """One sample for the expert: is `predicted_optimal` the right label for this (state, action)?"""

    demonstrator_id: str
    index: int  # row within the demonstrator's accepted samples
    state: np.ndarray
    action: np.ndarray
    score: float
    predicted_optimal: bool
    # drawn at random from the samples its label was given: how many of them it stands for (that
    # label's count over the draws from it), to estimate how many samples called optimal truly are.
    # 0: chosen for its confidence, a vote on the orientation
    represents: float = 0.0
    # a rival fit of the same fleet gives this sample the other label; its answer says which fit labels
    # this operator's samples right, not which way f points (Stage1Result.aligned)
    contested: bool = False

    @property
    def label_check(self) -> bool:
        return self.represents > 0

    @property
    def votes_on_orientation(self) -> bool:
        """Chosen for its confidence: the orientation vote's sample (neither a label check nor contested)."""
        return not (self.label_check or self.contested)


# Most samples one alignment query may ask about: someone answers each one, and a handful decide
# (a strict majority of confident samples); the rest only costs the expert time.
MAX_QUERY_SAMPLES = 200

# The estimate of how many samples called optimal truly are, below which α̂ is not trusted: with 5
# checks, fewer than 3 confirmed. Worked out on every stored fit the target table counts
# (bench/precision_queries_offline.py), a perfect expert would flag 3.94 of the 5 fits that were
# trusted while wrong, and 0.39 of the 77 right within 0.05.
MIN_LABEL_PRECISION = 0.5

# Contested samples asked of each operator whose α̂ two fits put further apart than RIVAL_MIN_GAP.
# Measured by simulation on saved fits (bench/rival_answers.py, 10 Hopper fleets of whole-episode
# skill, 6 x 5000): 5 per operator, 14.5 per fleet, chose the fit per operator to a mean abs α error of
# 0.018 (0.024 with 1 answer in 5 wrong), against 0.060 for the consensus fit alone and 0.038 for
# 5 answers choosing one fit for the whole fleet.
CONTESTED_PER_OPERATOR = 5
RIVAL_MIN_GAP = 0.05

# Returns, per query, whether the predicted label is correct; None when nobody answered.
QueryCallback = Callable[[Sequence[AlignmentQuery]], Sequence[bool] | None]


# What a user is told when the expert's answers fit neither orientation of f
INCONSISTENT_ADVICE = (
    "the expert found one label mostly right and the other mostly wrong: f is neither right nor upside "
    "down, so it was kept as trained; do not trust α̂ yet — ask more queries, or add demonstrators or episodes"
)


class AlignmentStatus(StrEnum):
    """What the alignment check concluded: the one list of statuses, which FleetExpertise.alignment
    carries (its ALIGNMENT_* constants) and run output records."""

    VERIFIED = "verified"  # the expert agreed with the predicted labels
    FLIPPED = "flipped"  # a majority said they were upside down: f and alpha were flipped
    INCONSISTENT = "inconsistent"  # one label mostly right, the other mostly wrong: f kept as trained
    NO_ANSWER = "no_answer"  # asked, nobody answered
    NOT_REQUESTED = "not_requested"  # nobody was asked
    TIMEOUT = "timeout"  # no verdict arrived before the scorer's verdict timeout


ANSWERED = (AlignmentStatus.VERIFIED, AlignmentStatus.FLIPPED, AlignmentStatus.INCONSISTENT)


@dataclass(frozen=True)
class AlignmentOutcome:
    status: AlignmentStatus
    queries: tuple[AlignmentQuery, ...] = ()
    label_correct: tuple[bool, ...] = ()

    @property
    def flipped(self) -> bool:
        return self.status == AlignmentStatus.FLIPPED

    @property
    def answered(self) -> bool:
        """An expert gave a verdict (whatever it was)."""
        return self.status in ANSWERED

    @property
    def votes(self) -> tuple[int, int]:
        """Of the answers on the orientation's samples (not the label checks), how many said "right", of how many."""
        votes = [right for q, right in zip(self.queries, self.label_correct, strict=True) if q.votes_on_orientation]
        return sum(votes), len(votes)

    def contests(self) -> dict[str, tuple[int, int, int]]:
        """Per operator asked about contested samples: (how many, how many the fit's own labels got
        right, how many the rival's did): the two label each one differently, so one of them is right."""
        tally: dict[str, list[int]] = {}
        for q, right in zip(self.queries, self.label_correct, strict=True):
            if q.contested:
                counts = tally.setdefault(q.demonstrator_id, [0, 0])
                counts[0] += 1
                counts[1] += int(right)
        return {demo_id: (n, own, n - own) for demo_id, (n, own) in tally.items()}

    @property
    def label_precision(self) -> tuple[float, int] | None:
        """The expert's estimate of the fraction of samples called optimal that truly are, from the
        label checks the outcome's fit calls optimal, and how many those are; None without any.

        Each check stands for the samples of the label it was drawn from, so the estimate holds for
        the fit as flipped, and for another fit whose labels the answers were reread for."""
        if not self.label_correct:
            return None
        flipped = self.flipped
        called = [
            (q.represents, q.predicted_optimal == right)
            for q, right in zip(self.queries, self.label_correct, strict=True)
            if q.label_check and q.predicted_optimal != flipped
        ]
        if not called:
            return None
        weight = sum(w for w, _ in called)
        return sum(w for w, truly in called if truly) / weight, len(called)

    def describe(self) -> str:
        """The verdict with the answers behind it, as the scorer and `hetero-il score` report it."""
        if not self.label_correct:
            return str(self.status)
        fair = [right for q, right in zip(self.queries, self.label_correct, strict=True) if not q.contested]
        text = f"{self.status} ({sum(fair)}/{len(fair)} labels right"
        if self.label_precision is not None:
            share, n = self.label_precision
            text += f"; label checks: about {share:.0%} of {n} samples called optimal truly are"
        if contests := self.contests():
            operators = "1 operator" if len(contests) == 1 else f"{len(contests)} operators"
            text += f"; {sum(n for n, _, _ in contests.values())} contested samples of {operators}"
        return text + ")"

    @property
    def advice(self) -> str | None:
        """What the user must be told about this verdict, if anything."""
        return INCONSISTENT_ADVICE if self.status == AlignmentStatus.INCONSISTENT else None


def select_queries(
    dataset: FleetDataset, scores: Sequence[np.ndarray], n: int, rng: np.random.Generator, checks: int = 0
) -> list[AlignmentQuery]:
    """n confident samples from across the fleet, about half predicted optimal and half not, then
    `checks` label checks: samples drawn at random from each label's.

    Confident ones (the most extreme quarter of each demonstrator's scores on each side of 0.5)
    are where an inversion is unambiguous to an expert; asking about both labels keeps a biased
    answerer from passing for an aligned one. But a fit can be right side up and still call many
    failures optimal: on the paper's construction at Swimmer's low levels, 4 of 5 fits called 36-63 %
    of π_sub's samples optimal while their confident samples were right. Only samples drawn at random
    from those called optimal measure that; drawing from both labels keeps the measure whichever way
    the orientation vote goes.
    """
    if not 1 <= n <= MAX_QUERY_SAMPLES:
        raise ValueError(f"{n} alignment queries asked for: a query asks about 1 to {MAX_QUERY_SAMPLES} samples")
    if not 0 <= checks <= MAX_QUERY_SAMPLES:
        raise ValueError(f"{checks} label checks asked for: a query checks 0 to {MAX_QUERY_SAMPLES} of each label")
    # every sample by its number in one run over the fleet, demonstrator by demonstrator
    starts = np.cumsum([0, *(len(s) for s in scores)])
    flat = np.concatenate([np.asarray(s) for s in scores]) > 0.5
    pools: dict[bool, np.ndarray] = {}
    for optimal in (True, False):
        confident = []
        for d, s in enumerate(scores):
            rows = np.flatnonzero((s > 0.5) == optimal)
            order = np.argsort(-np.abs(s[rows] - 0.5))
            confident.append(starts[d] + rows[order[: max(1, len(rows) // 4)]])
        pools[optimal] = np.concatenate(confident).astype(np.int64)
    want = {True: (n + 1) // 2, False: n // 2}
    for optimal in (True, False):  # one side short: take the rest from the other
        want[not optimal] += max(0, want[optimal] - len(pools[optimal]))
    chosen = [
        pools[optimal][rng.choice(len(pools[optimal]), size=min(want[optimal], len(pools[optimal])), replace=False)]
        for optimal in (True, False)
    ]
    represents = [0.0] * sum(map(len, chosen))
    for optimal in (True, False) if checks else ():
        pool = np.flatnonzero(flat == optimal)
        free = pool[~np.isin(pool, np.concatenate(chosen))]
        take = min(checks, len(free))
        if take:  # else f gives this label to no sample, or only to those already asked
            chosen.append(free[rng.choice(len(free), size=take, replace=False)])
            represents += [len(pool) / take] * take
    asked = np.concatenate(chosen)
    owners = np.searchsorted(starts, asked, side="right") - 1
    chosen_rows = [(int(d), int(i - starts[d])) for d, i in zip(owners, asked, strict=True)]
    demos = dataset.demonstrations
    rows = zip(chosen_rows, represents, strict=True)
    return [_query(demos[d], r, float(scores[d][r]), represents=w) for (d, r), w in rows]


def _query(demo, row: int, score: float, **kind) -> AlignmentQuery:
    """Sample `row` of demonstrator `demo` as the expert is shown it, labelled by `score`."""
    return AlignmentQuery(
        demonstrator_id=demo.demonstrator_id,
        index=int(row),
        state=demo.states[row].copy(),
        action=demo.actions[row].copy(),
        score=score,
        predicted_optimal=score > 0.5,
        **kind,
    )


def contested_queries(
    dataset: FleetDataset,
    own: tuple[np.ndarray, Sequence[np.ndarray]],
    rival: tuple[np.ndarray, Sequence[np.ndarray]],
    rng: np.random.Generator,
    asked: Sequence[AlignmentQuery] = (),
    per_operator: int = CONTESTED_PER_OPERATOR,
) -> list[AlignmentQuery]:
    """For every operator whose α̂ the two fits (each (alpha, per-sample scores)) put more than
    RIVAL_MIN_GAP apart, up to `per_operator` samples drawn at random from those they label
    differently, leaving out the samples already `asked`.

    The answers on an operator's contested samples say which fit labels its recordings right; where
    the fits agree they would tell nothing apart, and where they part on few samples the α̂ are close.
    """
    (alpha, scores), (rival_alpha, rival_scores) = own, rival
    taken = {(q.demonstrator_id, q.index) for q in asked}
    queries = []
    for d, demo in enumerate(dataset.demonstrations):
        if abs(float(alpha[d]) - float(rival_alpha[d])) <= RIVAL_MIN_GAP:
            continue
        labels, rival_labels = np.asarray(scores[d]) > 0.5, np.asarray(rival_scores[d]) > 0.5
        rows = [r for r in np.flatnonzero(labels != rival_labels) if (demo.demonstrator_id, int(r)) not in taken]
        for r in rng.choice(rows, size=min(per_operator, len(rows)), replace=False) if rows else ():
            queries.append(_query(demo, r, float(scores[d][r]), contested=True))
    return queries


def decide(queries: Sequence[AlignmentQuery], answers: Sequence[bool] | None) -> AlignmentOutcome:
    """Flip on a strict majority of 'wrong' answers, unless the two labels' answers contradict it.

    An inverted f gets most answers wrong both on the samples it calls optimal and on those it
    calls suboptimal. When one side is mostly wrong and the other mostly right, f is neither right
    nor inverted, and neither orientation can be trusted: on HalfCheetah's low test such answers
    came from fits off by one whole episode, where flipping helped some and hurt others equally.
    They give "inconsistent", which the user sees, and f is left as it is. A tie or silence leaves
    f as it is too.

    With label checks, a label's lean is read twice, from its confident answers and from all of
    them, and only a contradiction in both is "inconsistent": with 3 and 2 confident answers, an
    expert wrong one time in five made 4 of 10 right Hopper fits inconsistent, and the checks, a
    fair sample of each label, outvote such slips. A contradiction in the checks alone is a fit
    that calls many failures optimal, or, inverted, many optimal samples failures: the flip (a
    majority of all answers) still rights what the confident samples show to be upside down, and
    the checks' estimate of the labels' precision (AlignmentOutcome.label_precision) says the rest.
    """
    if answers is None:
        return AlignmentOutcome(AlignmentStatus.NO_ANSWER, tuple(queries))
    answers = tuple(bool(a) for a in answers)
    if len(answers) != len(queries):
        raise ValueError(f"{len(answers)} answers for {len(queries)} alignment queries: answer each query once")
    # contested samples are where two fits disagree, not a fair view of either: they weigh the two fits
    pairs = [(q, a) for q, a in zip(queries, answers, strict=True) if not q.contested]
    confident = [(q, a) for q, a in pairs if not q.label_check]
    if _contradicts(confident) and _contradicts(pairs):
        status = AlignmentStatus.INCONSISTENT
    else:
        status = AlignmentStatus.FLIPPED if _lean([a for _, a in pairs]) < 0 else AlignmentStatus.VERIFIED
    return AlignmentOutcome(status, tuple(queries), answers)


def reread(outcome: AlignmentOutcome, ids: Sequence[str], scores: Sequence[np.ndarray]) -> AlignmentOutcome:
    """The expert's answers read for another fit's labels of the same samples, decided anew.

    Each answer says what a sample truly is (the label it was shown, or the other one), so the
    answers judge any fit of the same fleet without asking again; `ids` and `scores` are that
    fit's demonstrators and per-sample scores.
    """
    row = {demo_id: d for d, demo_id in enumerate(ids)}
    queries, answers = [], []
    for q, right in zip(outcome.queries, outcome.label_correct, strict=True):
        score = float(scores[row[q.demonstrator_id]][q.index])
        queries.append(replace(q, score=score, predicted_optimal=score > 0.5))
        answers.append((score > 0.5) == (q.predicted_optimal == right))
    return decide(queries, answers)


def _contradicts(pairs: Sequence[tuple[AlignmentQuery, bool]]) -> bool:
    """One label's answers mostly "right", the other's mostly "wrong"."""
    return {1, -1} <= {_lean([a for q, a in pairs if q.predicted_optimal == side]) for side in (True, False)}


def _lean(answers: Sequence[bool]) -> int:
    """+1 if most answers say "right", -1 if most say "wrong", 0 on a tie (or none)."""
    return int(np.sign(2 * sum(answers) - len(answers)))


class GroundTruthOracle:
    """Answers alignment queries from a simulated fleet's labels, as a careful expert would, or, with
    `error`, as a careless one: each answer wrong with that probability (seeded by `seed`)."""

    def __init__(self, dataset: FleetDataset, truth: GroundTruth, error: float = 0.0, seed: int = 0):
        if not 0.0 <= error <= 1.0:
            raise ValueError(f"error is a probability, got {error}")
        self._labels = dict(zip(dataset.ids, truth.aligned(dataset), strict=False))
        self._error, self._rng = error, np.random.default_rng([seed, 7])

    def __call__(self, queries: Sequence[AlignmentQuery]) -> list[bool]:
        right = [bool(self._labels[q.demonstrator_id][q.index]) == q.predicted_optimal for q in queries]
        if not self._error:
            return right
        return [a != (self._rng.random() < self._error) for a in right]
