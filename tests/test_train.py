from __future__ import annotations

import numpy as np
import pytest
import torch

from abhm_cli.config import ModelSettings, TrainSettings
from abhm_cli.formats.checkpoint import load_checkpoint
from abhm_cli.metrics import roc_auc
from abhm_cli.model.build import make_model, plan_hinges
from abhm_cli.model.abhm import posterior_arrays
from abhm_cli.scan import FreeSegments, LabelledPoints, Samples
from abhm_cli.train import Trainer, TrainingInterrupted


def wall_points(n: int = 3000, seed: int = 0) -> LabelledPoints:
    """Occupied on a wall at x = 1, free elsewhere in [-1, 3] x [-1, 1]."""
    rng = np.random.default_rng(seed)
    occ = np.stack([1.0 + rng.normal(0, 0.03, n // 3), rng.uniform(-1, 1, n // 3)], axis=1)
    free = np.stack([rng.uniform(-1, 0.8, n - n // 3), rng.uniform(-1, 1, n - n // 3)], axis=1)
    xy = np.concatenate([occ, free])
    y = np.r_[np.ones(len(occ)), np.zeros(len(free))]
    return LabelledPoints(np.arange(len(y)) // 100, xy[:, 0], xy[:, 1], y)


def wall_samples(seed: int = 0) -> Samples:
    """Hits on the wall as points; free space as segments from x = -1 towards the wall."""
    rng = np.random.default_rng(seed)
    points = wall_points(seed=seed)
    hits = points.select(points.occupied == 1)
    n = 300
    oy = rng.uniform(-1, 1, n)
    free = FreeSegments(np.arange(n, dtype=np.int32), np.ones(n, np.float32), np.zeros(n, np.float32),
                        np.full(n, 1.8, np.float32), np.full(n, 6, np.int32), np.zeros(n), np.full(n, -1.0), oy)
    return Samples(hits, free)


def trainer(tmp_path, points: LabelledPoints | Samples, iterations: int = 60,
            warmup: float = TrainSettings.warmup_fraction, **model_kwargs) -> Trainer:
    samples = points if isinstance(points, Samples) else Samples(points, FreeSegments.empty())
    settings = ModelSettings(hinge_spacing=0.4, **model_kwargs)
    torch.manual_seed(0)
    model = make_model(plan_hinges(samples, (-1.2, -1.2, 1.6, 1.2), settings, 0), settings, samples.occupied_fraction)
    train = TrainSettings(iterations=iterations, batch_size=256, checkpoint_every=25, warmup_fraction=warmup)
    return Trainer(model, samples, train, tmp_path / "checkpoint.npz")


def test_training_separates_the_wall_from_free_space(tmp_path) -> None:
    points = wall_points()
    t = trainer(tmp_path, points, iterations=150)
    result = t.train()
    assert result.steps == 150 and (tmp_path / "checkpoint.npz").exists()
    assert result.history[-1]["elbo"] > result.history[0]["elbo"]
    test = wall_points(seed=1)
    p, _ = t.model.predict(torch.as_tensor(test.xy, dtype=torch.float32), t.model.table())
    assert roc_auc(p.numpy(), test.occupied) > 0.95


def test_free_segments_train_like_materialised_points(tmp_path) -> None:
    t = trainer(tmp_path, wall_samples(), iterations=150)
    assert t.n == 1000 + 1800
    xy, y = t._points(torch.arange(t.n), torch.Generator().manual_seed(0))
    free = xy[t.explicit:]
    assert float(y[t.explicit:].sum()) == 0 and float(y[: t.explicit].mean()) == 1
    assert float(free[:, 0].min()) >= -1.0 and float(free[:, 0].max()) <= 0.8 + 1e-6
    t.train()
    test = wall_points(seed=1)
    p, _ = t.model.predict(torch.as_tensor(test.xy, dtype=torch.float32), t.model.table())
    assert roc_auc(p.numpy(), test.occupied) > 0.95


def test_same_seed_same_posterior(tmp_path) -> None:
    points = wall_samples()
    a = trainer(tmp_path / "a", points)
    a.train()
    b = trainer(tmp_path / "b", points)
    b.train()
    for name, value in posterior_arrays(a.model).items():
        np.testing.assert_array_equal(value, posterior_arrays(b.model)[name], err_msg=name)


def test_interrupted_and_resumed_equals_uninterrupted(tmp_path) -> None:
    points = wall_samples()
    full = trainer(tmp_path / "full", points, iterations=70)
    full.train()

    part = trainer(tmp_path / "part", points, iterations=70)
    original = part.run_step

    def interrupt_at_33() -> dict[str, float]:
        record = original()
        if part.step == 33:
            raise KeyboardInterrupt
        return record

    part.run_step = interrupt_at_33  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        part.train()
    part.save_checkpoint()  # what the SIGINT path does after the step in flight

    resumed = trainer(tmp_path / "part", points, iterations=70)
    result = resumed.train(resume=True)
    assert result.resumed_from == 33 and result.steps == 70
    for name, value in posterior_arrays(full.model).items():
        np.testing.assert_array_equal(value, posterior_arrays(resumed.model)[name], err_msg=name)


def test_same_posterior_with_or_without_the_batch_thread(tmp_path) -> None:
    points = wall_samples()
    for name in "ab":
        (tmp_path / name).mkdir()
    # positions move from step 30 (not 75, the default warm-up), long enough for the lists to need rebuilding
    threaded = trainer(tmp_path / "a", points, iterations=150, warmup=0.2)
    threaded.train(prefetch=True)
    assert threaded.rebuilds >= 1  # the neighbour lists were rebuilt while the next batch was prepared
    single = trainer(tmp_path / "b", points, iterations=150, warmup=0.2)
    single.train(prefetch=False)
    assert torch.equal(threaded.model.theta, single.model.theta)


def test_sigint_stops_after_the_step_and_checkpoints(tmp_path) -> None:
    import os
    import signal

    points = wall_points()
    t = trainer(tmp_path, points, iterations=500)
    original = t.run_step

    def step_then_signal() -> dict[str, float]:
        record = original()
        if t.step == 12:
            os.kill(os.getpid(), signal.SIGINT)
        return record

    t.run_step = step_then_signal  # type: ignore[method-assign]
    with pytest.raises(TrainingInterrupted) as info:
        t.train()
    assert info.value.step == 12
    state = load_checkpoint(tmp_path / "checkpoint.npz")
    assert state["step"] == 12


@pytest.mark.parametrize("kwargs", [dict(learn_positions=False), dict(learn_lengthscales=False),
                                    dict(aggregation_lengthscales=[1.0, 0.3, 0.1])])
def test_stationary_variants_keep_frozen_parameters(tmp_path, kwargs) -> None:
    points = wall_points()
    t = trainer(tmp_path, points, iterations=40, **kwargs)
    before = posterior_arrays(t.model)
    t.train()
    after = posterior_arrays(t.model)
    if not t.model.learn_positions:
        np.testing.assert_array_equal(before["position_mean"], after["position_mean"])
    if not t.model.learn_lengthscales:
        np.testing.assert_array_equal(before["log_gamma_mean"], after["log_gamma_mean"])
    assert not np.array_equal(before["weight_mean"], after["weight_mean"])


@pytest.mark.parametrize("tamper,fragment,step", [
    # non-finite values show in the next step's KL, which covers every learned parameter
    (lambda m: m.weight_mean.data.__setitem__((0, 0), float("nan")), "weight_mean holds non-finite values", 8),
    (lambda m: m.position_rho.data.__setitem__((3, 1), float("inf")), "position_rho holds non-finite values", 8),
    # magnitudes are checked every HISTORY_EVERY (10) steps and before every checkpoint
    (lambda m: m.weight_mean.data.mul_(0).add_(1e7), "weights grew beyond", 10),
    (lambda m: m.position_offset.data.add_(1e4), "hinges flew apart", 10),
    (lambda m: m.log_gamma_mean.data.__setitem__((0, 0, 0), 85.0), "lengthscales collapsed", 10),
    (lambda m: m.log_gamma_mean.data.add_(100.0), "lengthscales collapsed", 8),  # its KL overflows at once
])
def test_divergence_is_detected_after_the_step_before_any_checkpoint(tmp_path, tamper, fragment, step) -> None:
    from abhm_cli.train import TrainingDiverged

    t = trainer(tmp_path, wall_points(), iterations=50)
    original = t.run_step

    def step_then_tamper() -> dict[str, float]:
        record = original()
        if t.step == 7:
            tamper(t.model)
        return record

    t.run_step = step_then_tamper  # type: ignore[method-assign]
    with pytest.raises(TrainingDiverged, match=fragment) as info:
        t.train()
    assert f"training diverged at step {step}" in info.value.line() and "learning_rate" in info.value.line()
    assert not (tmp_path / "checkpoint.npz").exists()  # checkpoints come every 25 steps: none yet


def test_fused_and_op_by_op_adam_agree(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    from abhm_cli.train import Adam

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    fused = trainer(tmp_path / "a", wall_points(), iterations=30)
    fused.train()
    monkeypatch.setattr(Adam, "fused", False)  # the form a torch without the fused kernel runs
    plain = trainer(tmp_path / "b", wall_points(), iterations=30)
    plain.train()
    torch.testing.assert_close(fused.model.theta, plain.model.theta, rtol=1e-3, atol=1e-4)
    assert not torch.equal(fused.model.theta, trainer(tmp_path / "b", wall_points()).model.theta)  # it trained
