"""Stage 2 benchmark: methods x fleets x seeds on recorded MuJoCo fleets, learning curves on the true reward.

    .venv/bin/python bench/stage2.py --policies bags/policies/Hopper-v5 --tests general low \
        --methods scoring scoring_no_relabel scoring_no_early_stop gail gail_os_oracle wgail bc \
        --seeds 0 1 2 --iterations 30 --env-steps 5000 --out bench/results/stage2 \
        --checkpoints runs/stage2_bench

For every (test, seed) a fleet is recorded afresh (Table 6 levels, 6 x 5000 samples by default)
and Stage 1 is fitted on it (Stage1Config defaults, the ground truth answering the alignment
queries as an expert would); then every method trains from that fit with the same budget, and
plain SAC on the true reward runs the same env-step budget in the same process, as the
throughput reference and an upper bound on return. Plain SAC is the trainer's own learner
(core/stage2/learner.py: SB3's SAC update, leaner) with none of Stage 2's additions, so that the
time ratio of a method to it is what Stage 2 adds (`bench/sac_speed.py` compares the learner with
SB3's own SAC). The deterministic actor is evaluated on the
true reward after every iteration (the same start states for every method and iteration).

Writes <out>/stage2.json (every iteration's record), and per task a learning-curve PNG and
<env>_<test>_curves.json (for `hetero-il report --learning-curves`); prints a markdown table, and
one of each method's difference from `bc_d_opt` on the same fleets (paired over seeds).
With --checkpoints every run checkpoints each iteration and a rerun of the same command resumes
where it stopped. --relabel-cost measures full-buffer against sample-time relabelling of the
replay buffer and exits.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from overrides import parse_overrides
from recorded_fleet import load_policies, record_and_fit
from run_meta import run_meta

from hetero_il_ros.core.atomic import atomic_write_text
from hetero_il_ros.core.demonstrators import evaluate, policy_from_sb3
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage2 import METHODS, SACConfig, Stage2Config, Stage2Trainer
from hetero_il_ros.core.stage2.learner import Stage2SAC
from hetero_il_ros.core.stage2.reward import log_score, relabel_replay_buffer
from hetero_il_ros.core.stage2.trainer import EVAL_SEED

LAST = 5  # the paper reports the mean over the last five checkpoints
REFERENCE_EPISODES = (
    100  # episodes behind each shipped policy's reference return (π*'s standard error ≤ 5 % on every task)
)
REFERENCE_SEED = 900_000  # their start states, apart from every evaluation's (EVAL_SEED + seed)
SAC_TRUE = "sac_true_reward_oracle"  # plain SAC on the env's reward: reads what imitation may not


def main() -> None:
    parser = build_parser()
    args = parser.parse_args()
    if args.merge:
        merge(args.merge, args.out, args.policies)
        return
    run(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", type=Path, default=Path("bags/policies/Hopper-v5"))
    parser.add_argument("--tests", nargs="+", default=["general", "low"], choices=["general", "low"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--demonstrators", type=int, default=6)
    parser.add_argument("--samples", type=int, default=5000, help="per demonstrator")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--env-steps", type=int, default=5000, help="SAC env steps per iteration")
    parser.add_argument("--f-steps", type=int, default=200, help="updates of f per iteration")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--no-sac-reference", action="store_true", help="skip plain SAC on the true reward")
    parser.add_argument(
        "--no-shift-reward", action="store_true", help="the paper's log f as is, never positive (see stage2/reward.py)"
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="Stage2Config changes for every method, e.g. standardise_states=false bc_steps=500",
    )
    parser.add_argument(
        "--sac",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="SACConfig changes for every method and plain SAC, e.g. train_freq=1 gradient_steps=2",
    )
    parser.add_argument("--checkpoints", type=Path, help="checkpoint every iteration here; resume what is there")
    parser.add_argument("--out", type=Path, default=Path("bench/results/stage2"))
    parser.add_argument("--relabel-cost", action="store_true", help="measure relabelling costs and exit")
    parser.add_argument("--merge", type=Path, nargs="+", metavar="STAGE2_JSON", help="report these as one run")
    return parser


def run(args: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    optimal, sub = load_policies(args.policies)
    env_id = optimal.metadata["env_id"]
    if args.relabel_cost:
        print(relabel_cost(env_id))
        return

    args.out.mkdir(parents=True, exist_ok=True)
    sac_changes = parse_overrides(args.sac, SACConfig)
    if "buffer_size" in sac_changes:
        raise SystemExit("--sac buffer_size: the buffer holds every env step of the run; it is not a setting here")
    buffer = min(SACConfig().buffer_size, SACConfig().learning_starts + args.iterations * args.env_steps)
    budget = {
        "env_steps": args.env_steps,
        "f_steps": args.f_steps,
        "eval_episodes": args.eval_episodes,
        # plain SAC's (methods keep SAC settings of their own, below); nothing is ever evicted
        "sac": dataclasses.replace(SACConfig(), **sac_changes, buffer_size=buffer),
    }
    changes = parse_overrides(args.set, Stage2Config)
    if taken := sorted(set(changes) & {*budget, "seed", "shift_reward"}):
        raise SystemExit(f"--set {', '.join(taken)}: these have their own options (--seeds, --env-steps, ...)")
    budget = {**changes, **budget}
    meta = run_meta(
        env_id=env_id,
        budget={**budget, "sac": dataclasses.asdict(budget["sac"]), "iterations": args.iterations},
        samples=args.samples,
        **measure_references(optimal, sub),
    )
    rows: list[dict] = []
    for seed in args.seeds:  # seed-major: a run cut short still covers every test and method
        for test in args.tests:
            dataset, truth, fit = fleet_and_stage1(optimal, sub, test, seed, args)
            for method in args.methods:
                base = METHODS[method]  # its own SAC settings stand, but for --sac and the buffer's size
                sac = dataclasses.replace(base.sac, **sac_changes, buffer_size=buffer)
                config = dataclasses.replace(
                    base, **{**budget, "sac": sac}, seed=seed, shift_reward=not args.no_shift_reward
                )
                where = None if args.checkpoints is None else args.checkpoints / env_id / test / str(seed) / method
                rows.append(run_method(env_id, dataset, truth, fit, method, config, args.iterations, where))
                rows[-1].update(test=test, seed=seed)
                write(args.out, meta, rows)
        if not args.no_sac_reference:  # it never sees the fleet, so once per seed serves every test
            rows.append({**run_sac_reference(env_id, budget, seed, args.iterations), "test": None, "seed": seed})
            write(args.out, meta, rows)
    report(args.out, meta, rows)


def report(out: Path, meta: dict, rows: list[dict]) -> None:
    """Learning-curve PNG and curves JSON per test, and the markdown table on stdout."""
    env_id = meta["env_id"]
    for test in dict.fromkeys(r["test"] for r in rows if r["test"] is not None):
        selected = [r for r in rows if r["test"] in (test, None)]
        plot(out / f"{env_id}_{test}.png", selected, f"{env_id} {test}", meta)
        atomic_write_text(out / f"{env_id}_{test}_curves.json", json.dumps(curves(selected), indent=1))
    print(summarise(rows, meta), paired(rows, meta), sep="\n\n")


def measure_references(optimal, sub) -> dict:
    """meta's `reference_returns` (what "÷ π*" divides by) and `reference_detail`: each shipped policy's
    mean true return over REFERENCE_EPISODES start states of their own, with its spread.

    Why not the return stored when the policy was selected: that is a 10-episode mean of the best of
    several snapshots, so it is biased upward (the best of noisy means) and, for a policy that falls
    in some episodes (Walker2d's π*: a standard deviation of half its mean), uncertain by more than
    the margins the targets are set at. The stored figure stays in `reference_detail`.
    """
    detail = {}
    for name, policy in (("*", optimal), ("sub", sub)):
        returns = evaluate(policy, policy.metadata["env_id"], REFERENCE_EPISODES, seed=REFERENCE_SEED)
        detail[name] = {
            "mean": float(returns.mean()),
            "std": float(returns.std()),
            "standard_error": float(returns.std() / np.sqrt(len(returns))),
            "episodes": len(returns),
            "seed": REFERENCE_SEED,
            "stored": policy.metadata.get("reeval_return_mean"),
        }
    return {"reference_returns": {n: d["mean"] for n, d in detail.items()}, "reference_detail": detail}


def merge(paths: list[Path], out: Path, policies: Path) -> None:
    """Report several result files of one task and budget (e.g. one process per test) as one run.
    Files written before the bench measured its reference returns get them measured now, from
    `policies`, which must be the task's."""
    loaded = [json.loads(p.read_text()) for p in paths]
    metas = [d["meta"] for d in loaded]
    for m in metas:  # results written before a SAC setting existed ran at its default
        m["budget"]["sac"] = {**dataclasses.asdict(SACConfig()), **m["budget"]["sac"]}
    for p, m in zip(paths[1:], metas[1:], strict=True):
        if (m["env_id"], m["budget"]) != (metas[0]["env_id"], metas[0]["budget"]):
            raise SystemExit(f"{p}: task or budget differs from {paths[0]}; only results of one budget can be merged")
    for m in metas:  # results written before meta held the fleet size: the command says it
        m.setdefault("samples", build_parser().parse_args(m["command"].split()[1:]).samples)
    meta = {**metas[0], "command": [m["command"] for m in metas], "merged_from": [str(p) for p in paths]}
    if "reference_detail" not in meta:
        optimal, sub = load_policies(policies)
        if optimal.metadata["env_id"] != meta["env_id"]:
            raise SystemExit(f"--policies {policies} is {optimal.metadata['env_id']}'s, the results {meta['env_id']}'s")
        meta.update(measure_references(optimal, sub))
    rows = [{**r, "run": str(p)} for p, d in zip(paths, loaded, strict=True) for r in d["rows"]]
    out.mkdir(parents=True, exist_ok=True)
    write(out, meta, rows)
    report(out, meta, rows)


def fleet_and_stage1(optimal, sub, test: str, seed: int, args):
    """A recorded Table 6 fleet and its Stage 1 fit (the simulated expert answers the alignment queries)."""
    fleet = record_and_fit(optimal, sub, test, seed, args.demonstrators, args.samples)
    dataset, truth, fit = fleet.dataset, fleet.truth, fleet.fit
    print(
        f"{test} seed {seed}: Stage 1 in {fit.timing['total_s']:.0f} s, α̂ = {np.round(fit.alpha, 3).tolist()} "
        f"(true {np.round(truth.realised_alphas(dataset), 3).tolist()})",
        file=sys.stderr,
        flush=True,
    )
    return dataset, truth, fit


def run_method(env_id, dataset, truth, fit, method: str, config, iterations: int, where: Path | None) -> dict:
    started = time.monotonic()
    if where is not None and (where / "latest").is_file():
        trainer = Stage2Trainer.resume(where, dataset)
    else:
        oracle = truth if config.uses_ground_truth else None
        trainer = Stage2Trainer.from_stage1(env_id, dataset, fit, config, truth=oracle, checkpoint_dir=where)

    def show(r) -> None:
        frozen = "" if r.d_opt_frozen is None else f" Δ={r.d_opt_changes} frozen={r.d_opt_frozen}"
        print(
            f"  {method} it {r.iteration}: return {r.eval_return:.0f} ± {r.eval_return_std:.0f} "
            f"({r.env_steps} steps, {r.timing['wall_s']:.0f} s){frozen}",
            file=sys.stderr,
            flush=True,
        )

    log = trainer.run(iterations, progress=show)
    truths = np.concatenate(truth.aligned(dataset))
    train_s = sum(r.timing["wall_s"] - r.timing["eval_s"] for r in log)
    return {
        "method": method,
        "config": config.to_dict(),
        "alpha_hat": fit.alpha.tolist(),
        "alpha_true": truth.realised_alphas(dataset).tolist(),
        "d_opt_precision": float(truths[trainer.positives].mean()) if len(trainer.positives) else None,
        "log": [dataclasses.asdict(r) for r in log],
        "env_steps_per_s": log[-1].env_steps / train_s if config.learns_from_reward else None,
        "wall_s": time.monotonic() - started,
    }


def run_sac_reference(env_id: str, budget: dict, seed: int, iterations: int) -> dict:
    """Plain SAC (the trainer's learner), same hyper-parameters and env-step schedule, on the env's own reward."""
    sac_config: SACConfig = budget["sac"]
    model = Stage2SAC("MlpPolicy", gym.make(env_id), seed=seed, device="cpu", verbose=0, **sac_config.kwargs())
    log, learn_s = [], 0.0
    for it in range(1, iterations + 1):
        steps = budget["env_steps"] + (sac_config.learning_starts if it == 1 else 0)
        t0 = time.monotonic()
        model.learn(steps, reset_num_timesteps=False, progress_bar=False)
        seconds = time.monotonic() - t0
        learn_s += seconds
        returns = evaluate(policy_from_sb3(model, {}), env_id, budget["eval_episodes"], seed=EVAL_SEED + seed)
        log.append(
            {
                "iteration": it,
                "env_steps": model.num_timesteps,
                "eval_return": float(returns.mean()),
                "eval_return_std": float(returns.std()),
                "timing": {"sac_s": seconds, "sac_steps_per_s": steps / seconds},
            }
        )
        print(f"  {SAC_TRUE} it {it}: return {returns.mean():.0f}", file=sys.stderr, flush=True)
    return {"method": SAC_TRUE, "log": log, "env_steps_per_s": model.num_timesteps / learn_s, "wall_s": learn_s}


def relabel_cost(env_id: str) -> str:
    """Full-buffer relabel (what the trainer does) vs sample-time relabel (one f pass per SAC batch)."""
    from stable_baselines3 import SAC

    env = gym.make(env_id)
    ds, da = env.observation_space.shape[0], env.action_space.shape[0]
    f = ScoringModel(ds, da).eval()
    batch, grad_steps = SACConfig().batch_size, 5000
    x = torch.randn(batch, ds + da)
    with torch.no_grad():
        t0 = time.perf_counter()
        for _ in range(200):
            f(x)
        per_batch = (time.perf_counter() - t0) / 200
    lines = [
        f"sample-time relabel: {per_batch * 1e3:.3f} ms per {batch}-row batch -> "
        f"{per_batch * grad_steps:.2f} s per iteration of {grad_steps} gradient steps",
        "| buffer transitions | full relabel s | µs per transition |",
        "|---|---|---|",
    ]
    for n in (15_000, 150_000, 1_000_000):
        model = SAC("MlpPolicy", env, buffer_size=n, device="cpu", verbose=0)
        buf = model.replay_buffer
        buf.observations[:] = np.random.default_rng(0).normal(size=buf.observations.shape)
        buf.actions[:] = np.random.default_rng(1).uniform(-1, 1, size=buf.actions.shape)
        buf.full = True
        t0 = time.perf_counter()
        relabel_replay_buffer(model, lambda s, a: log_score(f, s, a))
        seconds = time.perf_counter() - t0
        lines.append(f"| {n} | {seconds:.3f} | {seconds / n * 1e6:.2f} |")
        del model, buf
    return "\n".join(lines)


def write(out: Path, meta: dict, rows: list[dict]) -> None:
    atomic_write_text(out / "stage2.json", json.dumps({"meta": meta, "rows": rows}, indent=1))


def live_returns(logs: list[list[dict]], window: slice) -> np.ndarray | None:
    """The live actor's returns over `window` of every log (runs x iterations), or None unless every
    one of those iterations evaluated it (only runs with `actor_average` on do)."""
    values = [[it.get("eval_return_live") for it in log[window]] for log in logs]
    if any(v is None for run in values for v in run):
        return None
    return np.array(values, dtype=np.float64)


def plot(path: Path, rows: list[dict], title: str, meta: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for method in dict.fromkeys(r["method"] for r in rows):
        curves = [[it["eval_return"] for it in r["log"]] for r in rows if r["method"] == method]
        length = min(map(len, curves))
        y = np.array([c[:length] for c in curves])
        x = np.arange(1, length + 1)
        mean, std = y.mean(axis=0), y.std(axis=0)
        (line,) = ax.plot(x, mean, label=f"{method} ({len(curves)} seeds)", ls="--" if method == SAC_TRUE else "-")
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.15)
        live = live_returns([r["log"] for r in rows if r["method"] == method], slice(length))
        if live is not None:
            ax.plot(x, live.mean(axis=0), color=line.get_color(), lw=0.8, ls=":", label=f"{method}, live actor")
    for name, value in meta["reference_returns"].items():
        if value is not None:
            ax.axhline(value, color="grey", lw=0.8, ls=":")
            ax.annotate("π*" if name == "*" else f"π_{name}", (1, value), color="grey", fontsize=8)
    ax.set_xlabel(f"iteration ({meta['budget']['env_steps']} env steps each; BC: {METHODS['bc'].bc_steps} updates)")
    ax.set_ylabel("true return (deterministic actor)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def curves(rows: list[dict]) -> dict[str, list[list[float]]]:
    """Mean true return per iteration and method, in the format of `hetero-il report --learning-curves`."""
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        logs = [r["log"] for r in rows if r["method"] == method]
        length = min(map(len, logs))
        out[method] = [[i + 1, float(np.mean([log[i]["eval_return"] for log in logs]))] for i in range(length)]
        live = live_returns(logs, slice(length))
        if live is not None:
            out[f"{method} (live actor)"] = [[i + 1, float(v)] for i, v in enumerate(live.mean(axis=0))]
    return out


def labelling(row: dict, samples: int) -> dict[str, float] | None:
    """Table 8's figures for the final positive set: predicted optimal = in D_opt (or the oracle's set)."""
    if row.get("d_opt_precision") is None:
        return None
    positives = row["log"][-1]["d_opt_size"]
    total, optimal = samples * len(row["alpha_true"]), sum(round(a * samples) for a in row["alpha_true"])
    tp = round(row["d_opt_precision"] * positives)
    fp, fn = positives - tp, optimal - tp
    tn = total - tp - fp - fn
    return {"TP": tp, "TN": tn, "FP": fp, "FN": fn, "accuracy": (tp + tn) / total, "precision": tp / positives}


def last_return(row: dict) -> float:
    """A run's figure: its mean true return over the last LAST evaluations."""
    return float(np.mean([it["eval_return"] for it in row["log"][-LAST:]]))


def summarise(rows: list[dict], meta: dict) -> str:
    """Per test and method; π* is the shipped optimal policy's mean return (`measure_references`), and
    the ratio to the return stored at its selection is beside it."""
    samples, optimal = meta["samples"], meta["reference_returns"]["*"]
    ref = meta["reference_detail"]["*"]
    lines = [
        f"| test | method | seeds | return, mean of last {LAST} iterations (mean ± std over seeds) | "
        f"÷ π* ({ref['mean']:.0f} ± {ref['standard_error']:.0f}, {ref['episodes']} episodes) | "
        f"÷ π* as stored ({ref['stored']:.0f}) | "
        "live actor ÷ π* (the policy handed out is the average) | "
        "best iteration | D_opt accuracy / precision | TP / TN / FP / FN (mean) | "
        "env steps/s, whole iteration but evaluation | env steps/s, SAC phase (iterations ≥ 2) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for test, method in dict.fromkeys((r["test"] or "any", r["method"]) for r in rows):
        sel = [r for r in rows if (r["test"] or "any", r["method"]) == (test, method)]
        last = np.array([last_return(r) for r in sel])
        best = np.mean([max(it["eval_return"] for it in r["log"]) for r in sel])
        live_last = live_returns([r["log"] for r in sel], slice(-LAST, None))
        live = "-" if live_last is None else f"{live_last.mean() / optimal:.2f}"
        labels = [x for x in (labelling(r, samples) for r in sel) if x is not None]
        quality = counts = "-"
        if labels:
            quality = (
                f"{np.mean([x['accuracy'] for x in labels]):.4f} / {np.mean([x['precision'] for x in labels]):.4f}"
            )
            counts = " / ".join(f"{np.mean([x[c] for x in labels]):.0f}" for c in ("TP", "TN", "FP", "FN"))
        speed = [r["env_steps_per_s"] for r in sel if r.get("env_steps_per_s")]
        phase = [it["timing"]["sac_steps_per_s"] for r in sel for it in r["log"][1:] if "sac_s" in it["timing"]]
        lines.append(
            f"| {test} | {method} | {len(sel)} | {last.mean():.0f} ± {last.std():.0f} | {last.mean() / optimal:.2f} | "
            f"{last.mean() / ref['stored']:.2f} | {live} | {best:.0f} | {quality} | {counts} | "
            f"{_fmt(speed, '.0f')} | {_fmt(phase, '.0f')} |"
        )
    return "\n".join(lines)


def paired(rows: list[dict], meta: dict, baseline: str = "bc_d_opt") -> str:
    """Each method against `baseline` on the same fleets: ÷ π* of the last LAST iterations, per
    (run, test, seed), their difference, and its mean, spread and paired t over the pairs.

    Why paired: the fleet and its Stage 1 fit differ from seed to seed, and both methods train from
    the same one, so the difference of a pair is free of that spread; a merged report pairs only
    rows of the same result file (`run`), never a method's run with another run's baseline.
    """
    optimal = meta["reference_returns"]["*"]

    def last(r: dict) -> float:
        return last_return(r) / optimal

    def key(r: dict) -> tuple:
        return r.get("run"), r["test"], r["seed"]

    base = {key(r): last(r) for r in rows if r["method"] == baseline}
    lines = [
        f"| test | method − {baseline} (÷ π*, same fleets) | pairs | per seed | mean ± std (n − 1) | paired t |",
        "|---|---|---|---|---|---|",
    ]
    for test, method in dict.fromkeys((r["test"], r["method"]) for r in rows if r["method"] != baseline):
        pairs = [
            (r["seed"], last(r) - base[key(r)])
            for r in rows
            if (r["test"], r["method"]) == (test, method) and key(r) in base
        ]
        if not pairs:
            continue
        d = np.array([x for _, x in pairs])
        spread = d.std(ddof=1) if len(d) > 1 else float("nan")
        t = d.mean() / (spread / np.sqrt(len(d))) if len(d) > 1 and spread > 0 else float("nan")
        per_seed = ", ".join(f"{seed}: {x:+.3f}" for seed, x in pairs)
        lines.append(f"| {test} | {method} | {len(d)} | {per_seed} | {d.mean():+.3f} ± {spread:.3f} | {t:.1f} |")
    return "\n".join(lines)


def _fmt(values: list[float], spec: str) -> str:
    return format(np.mean(values), spec) if values else "-"


if __name__ == "__main__":
    main()
