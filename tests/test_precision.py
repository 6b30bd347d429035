"""Training in bfloat16 where the CPU has it: what it changes (the layers' products), what it does not
(the heads, the losses, scoring), and that Stage 1 and Stage 2's refinement learn the same in it."""

import dataclasses

import numpy as np
import pytest
import torch

from hetero_il_ros.app.settings import Stage1Settings, declared
from hetero_il_ros.app.training import TrainerSettings
from hetero_il_ros.core.alignment import GroundTruthOracle
from hetero_il_ros.core.em import fit_stage1
from hetero_il_ros.core.precision import PRECISIONS, native_bfloat16, resolve_precision, training_precision
from hetero_il_ros.core.scoring_model import ScoringModel
from hetero_il_ros.core.stage1_config import Stage1Config
from hetero_il_ros.core.stage2.config import Stage2Config
from hetero_il_ros.core.stage2.refinement import Refiner
from hetero_il_ros.core.synthetic import synthetic_fleet


def test_auto_is_bfloat16_exactly_where_the_cpu_computes_it_natively():
    assert resolve_precision("auto") == ("bfloat16" if native_bfloat16() else "float32")
    assert resolve_precision("auto", "cuda:0") == "float32"
    assert [resolve_precision(p) for p in ("float32", "bfloat16")] == ["float32", "bfloat16"]
    with pytest.raises(ValueError, match="auto.*float32.*bfloat16.*'half'"):
        resolve_precision("half")


@pytest.mark.parametrize(
    "make", [lambda: Stage1Config(precision="half"), lambda: Stage2Config(f_precision="half")], ids=["stage1", "stage2"]
)
def test_an_unknown_precision_is_refused_by_the_configurations(make):
    with pytest.raises(ValueError, match="precision must be one of"):
        make()


def test_one_declaration_binds_both_faces():
    """Stage 1's `precision` and the trainer's `f_precision` come from one declaration (same choices, help)."""
    s1 = next(d for d in declared(Stage1Settings) if d.name == "precision")
    s2 = next(d for d in declared(TrainerSettings) if d.name == "f_precision")
    assert s1.choices == s2.choices == PRECISIONS and s1.default == s2.default == "auto"
    assert TrainerSettings(f_precision="float32").config().f_precision == "float32"
    assert Stage1Settings(precision="bfloat16").config().precision == "bfloat16"


def test_only_the_layers_compute_in_bfloat16():
    model = ScoringModel(3, 2, hidden=(16, 16), outputs=4, head="consensus")
    x = torch.randn(8, 5)
    first = model.net[0]
    with training_precision("bfloat16"):
        assert first(x).dtype == torch.bfloat16
        assert model.raw(x).dtype == model.logit(x).dtype == torch.float32
    with training_precision("float32"):
        assert first(x).dtype == torch.float32
    assert first(x).dtype == torch.float32  # nothing leaks out of the context
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_stage1_learns_the_same_expertise_in_both_precisions(fast_config):
    ds, truth, _ = synthetic_fleet(np.linspace(0.1, 0.9, 6), samples=1000, separation=6.0, seed=1)
    true_alpha = truth.realised_alphas(ds)
    oracle = GroundTruthOracle(ds, truth)  # the paper's model needs it to orient the fit
    alphas = {
        p: fit_stage1(ds, dataclasses.replace(fast_config, precision=p), query=oracle).alpha
        for p in ("float32", "bfloat16")
    }
    for alpha in alphas.values():
        assert np.abs(alpha - true_alpha).mean() < 0.02
    # measured: 0.001 on the Intel Xeon (AVX-512); 0.015 on an AMD EPYC with AVX512-BF16, where the two
    # runs part early and bfloat16 ends the nearer to the truth (mean abs error 0.010 against 0.012)
    assert np.abs(alphas["float32"] - alphas["bfloat16"]).max() < 0.025


def test_refinement_moves_f_the_same_way_in_both_precisions():
    """200 updates of Eq. 8 from one start and one random stream: f on every sample ends where float32 puts it."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3000, 6)).astype(np.float32)
    x[1500:, 4:] += 2.0  # the agent's samples: another action
    z = np.repeat(np.arange(3), 500).astype(np.int64)
    start = ScoringModel(4, 2, hidden=(64, 64))
    start.set_normalisation(x)
    before, scores = start.score(x), {}
    for precision in ("float32", "bfloat16"):
        model = ScoringModel(4, 2, hidden=(64, 64))
        model.load_state_dict(start.state_dict())
        config = Stage2Config(f_steps=200, f_batch=256, f_lr=1e-3, f_precision=precision)
        refiner = Refiner(model, x[:1500], z, np.array([0.2, 0.5, 0.8]), np.full(3, 1 / 3), config)
        refiner.update(x[1500:], np.arange(1000, 1500), None, np.random.default_rng(1))
        scores[precision] = model.score(x)
    assert scores["float32"][1500:].mean() < 0.2 < before[1500:].mean()  # it pushed the agent's samples down
    moved = np.abs(scores["float32"] - before).mean()  # measured: 0.28
    assert np.abs(scores["float32"] - scores["bfloat16"]).mean() < 0.05 * moved  # measured: 0.0002


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_the_optimiser_updates_f_bit_for_bit_as_adams_per_tensor_loop(precision):
    """core/optimiser.adam is the multi-tensor update for speed only: 50 steps of f, each weight equal."""
    from hetero_il_ros.core.optimiser import adam

    def trained(make_opt) -> list[torch.Tensor]:
        torch.manual_seed(0)
        model = ScoringModel(11, 3, (64, 64), outputs=6, head="consensus")
        opt = make_opt(model.parameters())
        gen = torch.Generator().manual_seed(1)
        x, z = torch.randn(256, 14, generator=gen), torch.randint(0, 6, (256,), generator=gen)
        for _ in range(50):
            with training_precision(precision):
                loss = torch.nn.functional.cross_entropy(model.raw(x), z)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return [p.detach() for p in model.parameters()]

    fast = trained(lambda p: adam(p, 1e-3))
    loop = trained(lambda p: torch.optim.Adam(p, lr=1e-3))
    torch.manual_seed(0)
    start = ScoringModel(11, 3, (64, 64), outputs=6, head="consensus")
    assert all(torch.equal(a, b) for a, b in zip(fast, loop, strict=True))
    assert not torch.equal(fast[0], start.net[0].weight)  # it trained
