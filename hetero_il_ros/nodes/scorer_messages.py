"""The scorer session's results and answers as hetero_il_msgs messages (the scorer node publishes them)."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
from hetero_il_msgs.msg import AlignmentSample, DemonstratorExpertise, FleetExpertise, ScoreChunk, ScorerStatus

from hetero_il_ros.app.contracts import ScorerPhase
from hetero_il_ros.app.scoring import Results, ScoringSession
from hetero_il_ros.core.alignment import AlignmentQuery
from hetero_il_ros.core.trust import LEVEL
from hetero_il_ros.nodes.common import f32


def status_msg(session: ScoringSession) -> ScorerStatus:
    msg = ScorerStatus(
        phase=session.phase,
        message=session.message,
        restarts_total=session.config.restarts,
        epochs_total=session.config.epochs,
        eta_s=math.nan,
    )
    if session.phase == ScorerPhase.TRAINING and (p := session.progress) is not None:
        # unit k of R of the model the event names: auto trains the paper's restarts and the consensus folds
        msg.model, msg.restart, msg.restarts_total = p.model, p.restart, p.restarts
        msg.epoch, msg.epochs_total, msg.dispersion, msg.eta_s = p.epoch, p.epochs, p.dispersion, p.eta_s
    elif (res := session.result) is not None:
        # the fit held, not the last unit trained: that may have been a rival the verdict weighs it against
        msg.model, msg.dispersion, msg.eta_s = res.config.model, float(np.var(res.alpha)), 0.0
    return msg


def expertise_msg(out: Results) -> FleetExpertise:
    res, trust = out.result, out.trust
    return FleetExpertise(
        run_id=out.run_id,
        e_step=res.config.e_step,
        pool=res.config.pool if res.pooled else "sample",
        homogeneity=math.nan if res.homogeneity is None else res.homogeneity,
        restarts_total=len(res.restarts),
        restarts_accepted=sum(r.accepted for r in res.restarts),
        selected_restart=res.selected,
        dispersion=float(np.var(res.alpha)),
        alignment=res.alignment.status,
        model_dir=str(out.model_dir.resolve()),
        model=res.config.model,  # the model fitted (a choosing setting resolves to one)
        trusted=trust.trusted,
        trust_reasons=list(trust.reasons),
        trust_cautions=list(trust.cautions),
        interval_level=LEVEL,
        demonstrators=[
            DemonstratorExpertise(
                demonstrator_id=i,
                alpha=float(a),
                num_samples=len(s),
                num_dropped=res.dropped.get(i, 0),
                alpha_low=float(lo),
                alpha_high=float(hi),
            )
            for i, a, s, lo, hi in zip(res.ids, res.alpha, res.scores, trust.low, trust.high, strict=True)
        ],
    )


def score_chunks(out: Results, size: int) -> Iterator[ScoreChunk]:
    """Every demonstrator's scores in chunks of `size`, in order."""
    for demo_id, scores in zip(out.result.ids, out.result.scores, strict=True):
        for start in range(0, len(scores), size):
            part = scores[start : start + size]
            last = start + len(part) >= len(scores)
            yield ScoreChunk(run_id=out.run_id, demonstrator_id=demo_id, first_index=start, scores=f32(part), last=last)


def alignment_samples(queries: Sequence[AlignmentQuery]) -> list[AlignmentSample]:
    return [
        AlignmentSample(
            demonstrator_id=q.demonstrator_id,
            index=q.index,
            state=f32(q.state),
            action=f32(q.action),
            score=q.score,
            predicted_optimal=q.predicted_optimal,
        )
        for q in queries
    ]
