"""A rival fit, and the expert's answers weighing it against the default fit operator by operator.

Two fits have a rival (stage1_base.Rival) when an expert is to answer the alignment query. Where auto
keeps the consensus fit or the paper's but cannot trust it, it also fits the mixture model to the
same fleet (em._rival). And a mixture fit is fitted again, cross-fitted, from its own posteriors; that fit is
its rival where the two part (stage1_mixture.cross_fit_plan). The query then adds, for every
operator whose α̂ the two fits put apart, samples the two label differently
(alignment.contested_queries). Each answer there says which of the two fits labels that sample right,
so the share w of an operator's contested answers that confirm the fit's own labels is how often that
fit is right where the two differ. The operator's scores become w · the fit's + (1 - w) · the rival's,
and its α̂ the same mixture of the two α̂: unanimous answers take one fit whole, split answers the
part of the contested samples they found optimal. Choosing one fit instead puts the whole contested
part on one side when the answers say it is mixed. Measured side by side on the same fits and answers
(bench/stage1.py and bench/stage1_trust.py with bench/one_fit.py): mean abs α error 0.076 against
0.078 on 20 lapsing fleets (HalfCheetah 0.016 against 0.031, the other three tasks 0.002-0.003
worse), 0.014 against 0.021 on 10 Hopper fleets of few long episodes, and 0.036 against 0.049 on 5
of them with 1 answer in 5 wrong. It loses where both fits miss on the same side: the answers
weigh the contested samples right, and the error lies in the samples the two label alike.

Why: on fleets of whole-episode skill and few long episodes the two models fail on different
operators. Measured (bench/stage1_trust.py --models auto mixture, Hopper identifiable-separate,
6 x 5000, 10 seeds): mean abs α error 0.060 for the consensus fit, 0.054 for the mixture's, and
every operator either missed by more than 0.1 (20 of 60) was one where the fits part by 0.115 or
more. The consensus classifier calls whole π* episodes failures for operators whose failures
derive from π* (noise, bias, lag), the mixture model takes some failures for π*; an expert can tell
which from a few samples. Simulated on those fits (bench/rival_answers.py), 5 answers per operator
apart chose to 0.018 (0.024 with 1 answer in 5 wrong); built, on the same 10 fleets with the ground
truth answering, 0.021 (0.033 with 1 answer in 5 wrong, one fleet made worse), each fit taking
about 1.9x as long (bench/stage1_trust.py --kinds identifiable-separate --expert, bench/results/issue12/rival/).

A result that mixes a consensus fit and its mixture rival takes the mixture fit's settings and
restarts (the trust verdict judges its α̂ as a mixture fit's, whose intervals widen to hold the
mixture fits' estimates too). Any result that takes some operator from its rival gets a new f,
the one-logit classifier trained on the chosen scores, so that Stage 2 and new samples are scored
by the labels that were kept; only a rival that takes every operator and has an f of its own
brings that f.
"""

from __future__ import annotations

import numpy as np

from hetero_il_ros.core.alignment import RIVAL_MIN_GAP
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.stage1_base import Rival, Stage1Result
from hetero_il_ros.core.stage1_mixture import soft_label_f


def answer_weights(contests: dict[str, tuple[int, int, int]]) -> dict[str, float]:
    """Per contested operator (AlignmentOutcome.contests), the share of its contested answers that
    confirm the fit's own labels: each such sample is labelled one way by the fit and the other by its
    rival, so this is how often the fit is right where the two differ, and one minus it the rival's."""
    return {demo_id: right / n for demo_id, (n, right, _) in contests.items()}


def weigh_per_operator(own: Stage1Result, rival: Rival, dataset: FleetDataset) -> Stage1Result:
    """`own`, its expert's verdict applied, with each contested operator's α̂ and scores weighed
    between it and `rival` by the share of its contested answers each fit got right (`answer_weights`):
    w · own + (1 - w) · rival, so unanimous answers take one fit whole."""
    outcome = own.alignment
    # only the paper's fit flips, and then its contested labels are the rival's: nothing to weigh
    contests = {} if outcome.flipped else outcome.contests()
    weights = answer_weights(contests)
    names = rival.names
    row = {demo_id: i for i, demo_id in enumerate(own.ids)}
    alpha, scores = own.alpha.copy(), list(own.scores)
    record, taken = {}, []
    for demo_id, (n, right, rival_right) in contests.items():
        i, w = row[demo_id], weights[demo_id]
        if w < 1:
            taken.append(i)
            alpha[i] = w * own.alpha[i] + (1 - w) * rival.alpha[i]
            scores[i] = w * np.asarray(own.scores[i]) + (1 - w) * np.asarray(rival.scores[i])
        record[demo_id] = {
            "asked": n,
            f"{names[0]}_right": right,
            f"{names[1]}_right": rival_right,
            f"{names[0]}_alpha": float(own.alpha[i]),
            f"{names[1]}_alpha": float(rival.alpha[i]),
            "alpha": float(alpha[i]),
            "kept": _taken_from(names, right, rival_right),
        }
    reason = _reason(names, record, outcome.flipped)
    per_operator = {"fits": list(names), "operators": record, "reason": reason}
    choice = {**(own.model_choice or {}), "per_operator": per_operator}
    if not taken:
        own.model_choice = choice
        own.rival = None
        return own
    whole = len(taken) == len(own.ids) and not any(weights[own.ids[i]] for i in taken)
    base = own if rival.result is None else rival.result  # whose settings and restarts the result carries
    model = rival.result.model if whole and rival.result is not None else soft_label_f(dataset, base.config, scores)
    if rival.result is None:  # another fit of the same model: the model and why it was chosen stand
        summary = {}
    else:
        summary = {"chosen": names[1] if whole else f"{names[0]} and {names[1]}, per operator", "reason": reason}
    return Stage1Result(
        own.ids,
        alpha,
        model,
        scores,
        base.restarts,
        base.selected,
        outcome,
        base.config,
        {**own.timing, "persistence": base.timing.get("persistence", 0.0)},
        own.dropped,
        own.pooled or base.pooled,
        None,  # the chain of the operators taken chooses its persistence: no pooling choice to contradict
        {**choice, **summary},
    )


def _taken_from(names: tuple[str, str], right: int, rival_right: int) -> str:
    """Which fit an operator's α̂ came from: one fit's name where the answers were unanimous, else both
    with the share each got right."""
    if not rival_right:
        return names[0]
    if not right:
        return names[1]
    n = right + rival_right
    return f"{right}/{n} {names[0]}, {rival_right}/{n} {names[1]}"


def _reason(names: tuple[str, str], record: dict[str, dict], flipped: bool = False) -> str:
    """What the answers did, in words: what each contested operator's α̂ was taken from."""
    if flipped:
        return (
            f"the expert's verdict flipped the {names[0]} fit, so on the samples it and the {names[1]} fit "
            "labelled differently the two now agree: nothing left to weigh"
        )
    if not record:
        return (
            f"no sample was contested: the {names[0]} and {names[1]} fits put no operator's α̂ more than "
            f"{RIVAL_MIN_GAP:g} apart with labels that differ"
        )
    each = "; ".join(f"{demo_id!r} α̂ {entry['alpha']:.3f} ({entry['kept']})" for demo_id, entry in record.items())
    return (
        f"the expert's answers on samples the {names[0]} and {names[1]} fits label differently weighed each "
        f"contested operator's α̂ between the two fits by the answers each got right: {each}; on the rest the "
        f"fits agree within {RIVAL_MIN_GAP:g}"
    )
