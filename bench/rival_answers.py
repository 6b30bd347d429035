"""Could an expert's answers on the samples two fits label differently choose between the fits?

    .venv/bin/python bench/rival_answers.py bench/results/issue12/separate_models/scores --rival mixture

Reads the per-sample scores `bench/stage1_trust.py --scores DIR --models auto mixture` saved for every
fleet, and simulates an expert who is asked about samples drawn at random from those the default fit
(`auto`) and the rival label differently, answering each from the true label (wrong with
probability --expert-error). Two rules, each over `--draws` random draws of the asked samples:
  fleet     k samples from the whole fleet's contested ones; the fit whose labels more answers
            confirm is kept for every operator (a tie keeps auto);
  operator  k samples from each operator's contested ones, where the two fits' α̂ part by more than
            --min-gap; each such operator gets the α̂ of the fit its own answers confirm.
Beside them, the fits alone and the oracles no rule can beat (the better fit per fleet, per operator).
Nothing is fitted here: the rules are compared on the same fits.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Pair:
    name: str
    truth: np.ndarray  # per operator: realised α
    alpha: dict[str, np.ndarray]  # fit -> α̂
    labels: dict[str, list[np.ndarray]]  # fit -> per operator, each sample's label (score > 0.5)
    optimal: list[np.ndarray]  # per operator, each sample's true label


def load_pairs(folder: Path, rival: str) -> list[Pair]:
    pairs = []
    for base in sorted(folder.glob("*_auto.npz")):
        other = base.with_name(base.name.replace("_auto.npz", f"_{rival}.npz"))
        if not other.is_file():
            continue
        fits = {}
        for fit, path in (("auto", base), (rival, other)):
            with np.load(path, allow_pickle=False) as z:
                fits[fit] = {k: z[k] for k in z.files}
        cuts = np.cumsum(fits["auto"]["sizes"])[:-1]
        pairs.append(
            Pair(
                base.name.removesuffix("_auto.npz"),
                fits["auto"]["alpha_true"],
                {k: v["alpha_hat"] for k, v in fits.items()},
                {k: np.split(v["scores"] > 0.5, cuts) for k, v in fits.items()},
                np.split(fits["auto"]["optimal"].astype(bool), cuts),
            )
        )
    return pairs


def _answers(truth: np.ndarray, rng: np.random.Generator, error: float) -> np.ndarray:
    wrong = rng.random(len(truth)) < error
    return truth ^ wrong


def fleet_rule(p: Pair, rival: str, k: int, rng: np.random.Generator, error: float) -> tuple[np.ndarray, int]:
    """(the α̂ kept, answers asked)."""
    a, b = np.concatenate(p.labels["auto"]), np.concatenate(p.labels[rival])
    contested = np.flatnonzero(a != b)
    if not len(contested):
        return p.alpha["auto"], 0
    asked = rng.choice(contested, size=min(k, len(contested)), replace=False)
    said = _answers(np.concatenate(p.optimal)[asked], rng, error)
    auto_right, rival_right = int((a[asked] == said).sum()), int((b[asked] == said).sum())
    return (p.alpha[rival] if rival_right > auto_right else p.alpha["auto"]), len(asked)


def operator_rule(
    p: Pair, rival: str, k: int, rng: np.random.Generator, error: float, min_gap: float
) -> tuple[np.ndarray, int]:
    kept, asked_n = p.alpha["auto"].copy(), 0
    for i in np.flatnonzero(np.abs(p.alpha["auto"] - p.alpha[rival]) > min_gap):
        a, b = p.labels["auto"][i], p.labels[rival][i]
        contested = np.flatnonzero(a != b)
        if not len(contested):
            continue
        asked = rng.choice(contested, size=min(k, len(contested)), replace=False)
        said = _answers(p.optimal[i][asked], rng, error)
        asked_n += len(asked)
        if int((b[asked] == said).sum()) > int((a[asked] == said).sum()):
            kept[i] = p.alpha[rival][i]
    return kept, asked_n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path)
    parser.add_argument("--rival", default="mixture")
    parser.add_argument("--answers", type=int, nargs="+", default=[1, 3, 5, 10])
    parser.add_argument("--draws", type=int, default=200)
    parser.add_argument("--expert-error", type=float, default=0.0)
    parser.add_argument("--min-gap", type=float, default=0.05)
    args = parser.parse_args()
    pairs = load_pairs(args.folder, args.rival)
    if not pairs:
        raise SystemExit(f"{args.folder}: no pair of *_auto.npz and *_{args.rival}.npz")
    rng = np.random.default_rng(0)

    def err(alpha: np.ndarray, p: Pair) -> float:
        return float(np.abs(alpha - p.truth).mean())

    print(f"{len(pairs)} fleets; expert wrong with probability {args.expert_error}")
    print("| rule | answers asked per fleet | mean abs α error |\n|---|---|---|")
    for fit in ("auto", args.rival):
        print(f"| {fit} alone | 0 | {np.mean([err(p.alpha[fit], p) for p in pairs]):.4f} |")
    best = np.mean([min(err(p.alpha["auto"], p), err(p.alpha[args.rival], p)) for p in pairs])
    per_op = np.mean(
        [np.minimum(np.abs(p.alpha["auto"] - p.truth), np.abs(p.alpha[args.rival] - p.truth)).mean() for p in pairs]
    )
    print(f"| the better fit per fleet (oracle) | – | {best:.4f} |")
    print(f"| the better fit per operator (oracle) | – | {per_op:.4f} |")
    for name, rule in (("fleet", fleet_rule), ("operator", operator_rule)):
        for k in args.answers:
            errors, asked = [], []
            for _ in range(args.draws):
                for p in pairs:
                    extra = (args.min_gap,) if name == "operator" else ()
                    alpha, n = rule(p, args.rival, k, rng, args.expert_error, *extra)
                    errors.append(err(alpha, p))
                    asked.append(n)
            print(
                f"| {name}, {k} per {'fleet' if name == 'fleet' else 'operator apart'} | {np.mean(asked):.1f} | "
                f"{np.mean(errors):.4f} |"
            )


if __name__ == "__main__":
    main()
