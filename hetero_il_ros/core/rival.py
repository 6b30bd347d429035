"""A rival fit, and the expert's answers choosing between it and the default fit operator by operator.

Two fits have a rival (stage1_base.Rival) when an expert is to answer the alignment query. Where auto
keeps the consensus fit but cannot trust it, it also fits the mixture model to the same fleet
(em._rival). And a mixture fit is fitted again, cross-fitted, from its own posteriors; that fit is
its rival where the two part (stage1_mixture.cross_fit_plan). The query then adds, for every
operator whose α̂ the two fits put apart, samples the two label differently
(alignment.contested_queries); each operator keeps the α̂ and scores of the fit whose labels its
answers confirm more often, a tie keeping the fit's own.

Why: on fleets of whole-episode skill and few long episodes the two models fail on different
operators. Measured (bench/stage1_trust.py --models auto mixture, Hopper identifiable-separate,
6 x 5000, 10 seeds): mean abs α error 0.060 for the consensus fit, 0.054 for the mixture's, and
every operator either missed by more than 0.1 (20 of 60) was one where the fits part by 0.115 or
more. The consensus classifier calls whole π* episodes failures for operators whose failures
derive from π* (noise, bias, lag), the mixture model takes some failures for π*; an expert can tell
which from a few samples. Simulated on those fits (bench/rival_answers.py), 5 answers per operator
apart chose to 0.018 (0.024 with 1 answer in 5 wrong); built, on the same 10 fleets with the ground
truth answering, 0.021 (0.033 with 1 answer in 5 wrong, one fleet made worse), each fit taking
about 1.9x as long (BENCHMARKS.md, "Few long episodes: the expert's answers now choose").

A result that mixes a consensus fit and its mixture rival takes the mixture fit's settings and
restarts (the trust verdict judges its α̂ as a mixture fit's, whose intervals widen to hold the
mixture fits' estimates too). Any result that takes some operator from its rival gets a new f,
the one-logit classifier trained on the chosen scores, so that Stage 2 and new samples are scored
by the labels that were kept; only a rival that takes every operator and has an f of its own
brings that f.
"""

from __future__ import annotations

from hetero_il_ros.core.alignment import RIVAL_MIN_GAP
from hetero_il_ros.core.dataset import FleetDataset
from hetero_il_ros.core.stage1_base import Rival, Stage1Result
from hetero_il_ros.core.stage1_mixture import soft_label_f


def choose_per_operator(own: Stage1Result, rival: Rival, dataset: FleetDataset) -> Stage1Result:
    """`own`, its expert's verdict applied, with each contested operator's α̂ and scores replaced by
    `rival`'s where the answers on its contested samples confirm the rival's labels more often."""
    outcome = own.alignment
    contests = outcome.contests()
    names = rival.names
    rival_wins = {demo_id for demo_id, (_, right, rival_right) in contests.items() if rival_right > right}
    record = {
        demo_id: {
            "asked": n,
            f"{names[0]}_right": right,
            f"{names[1]}_right": rival_right,
            "kept": names[1] if demo_id in rival_wins else names[0],
        }
        for demo_id, (n, right, rival_right) in contests.items()
    }
    taken = [i for i, demo_id in enumerate(own.ids) if demo_id in rival_wins]
    reason = _reason(names, [own.ids[i] for i in taken], len(contests))
    choice = {**(own.model_choice or {}), "per_operator": {"operators": record, "reason": reason}}
    if not taken:
        own.model_choice = choice
        own.rival = None
        return own
    alpha, scores = own.alpha.copy(), list(own.scores)
    for i in taken:
        alpha[i], scores[i] = rival.alpha[i], rival.scores[i]
    whole = len(taken) == len(own.ids)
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


def _reason(names: tuple[str, str], taken: list[str], contested: int) -> str:
    """What the choice was, in words: which operators took the rival fit, how many kept their own."""
    if not contested:
        return (
            f"no sample was contested: the {names[0]} and {names[1]} fits put no operator's α̂ more than "
            f"{RIVAL_MIN_GAP:g} apart with labels that differ"
        )
    kept = f" and kept the {names[0]} fit for {contested - len(taken)} other operator(s) they part on"
    return (
        f"the expert's answers on samples the {names[0]} and {names[1]} fits label differently chose the "
        f"{names[1]} fit for {', '.join(repr(d) for d in taken) if taken else 'no operator'}"
        + (kept if contested > len(taken) else "")
        + f"; on the rest the fits agree within {RIVAL_MIN_GAP:g}"
    )
