"""Fault injection: checkpoints tampered entry by entry (formats/checkpoint.md, "What Trainer stores").

A checkpoint is validated as strictly as a model file before ``build --resume`` uses any of it:
types, dtypes, shapes, finite values, ranges, and consistency with the build (its samples, its
stored settings, its step). Each tampered entry is exit 3 naming it, nothing is trained and no model
is written; an untampered checkpoint, saved again, still resumes."""

from __future__ import annotations

import math
import os
import shutil
import signal
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from abhm_cli.formats.checkpoint import load_checkpoint, save_checkpoint
from tests.conftest import FAULT_FAST
from tests.faults import error_line, invoke, listing

SETTINGS = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def finished_build(fault_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A build directory whose checkpoint is the end of training (step 20) and whose model is gone."""
    out = tmp_path_factory.mktemp("finished") / "b"
    assert invoke("build", fault_world, "-o", out, *FAULT_FAST).exit_code == 0
    (out / "model.npz").unlink()
    return out


@pytest.fixture(scope="module")
def midway_build(fault_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A build of 40 steps interrupted (one SIGINT) at step 13, in its warm-up (20 steps): the
    kernels have not moved yet."""
    from abhm_cli.train import Trainer

    out = tmp_path_factory.mktemp("midway") / "b"
    original = Trainer.run_step

    def interrupting(self: Trainer) -> dict[str, float]:
        record = original(self)
        if self.step == 13:
            os.kill(os.getpid(), signal.SIGINT)
        return record

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Trainer, "run_step", interrupting)
        result = invoke("build", fault_world, "-o", out, *FAULT_FAST[2:], "--iterations", "40")
    assert result.exit_code == 130, result.output
    assert load_checkpoint(out / "checkpoint.npz")["step"] == 13
    return out


def _copy(build: Path, tmp_path: Path) -> Path:
    out = tmp_path / "b"
    shutil.copytree(build, out)
    return out


def _resume(out: Path, world: Path) -> Any:
    return invoke("build", world, "-o", out, "--resume")


def _refused(out: Path, world: Path, start: str) -> str:
    """Resume is exit 3, one line naming the checkpoint and ``start``, and nothing is written."""
    before = listing(out)
    result = _resume(out, world)
    assert result.exit_code == 3, result.output
    line = error_line(result)
    assert line.startswith(f"Error: {out / 'checkpoint.npz'}: {start}"), line
    assert listing(out) == before and "model.npz" not in before
    return line


def test_an_untampered_checkpoint_saved_again_resumes(finished_build: Path, midway_build: Path, fault_world: Path,
                                                      tmp_path: Path) -> None:
    for i, build in enumerate((finished_build, midway_build)):
        out = _copy(build, tmp_path / str(i))
        save_checkpoint(out / "checkpoint.npz", load_checkpoint(out / "checkpoint.npz"))
        result = _resume(out, fault_world)
        assert result.exit_code == 0, result.output
        assert (out / "model.npz").exists()


def _group(state: dict, name: str) -> dict:
    return next(g for g in state["optimizer"]["param_groups"] if g["name"] == name)


def _moments(state: dict) -> dict:
    return state["optimizer"]["state"][0]


def _set(path: tuple, value: Any) -> Callable[[dict], None]:
    def change(state: dict) -> None:
        node = state
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value(node[path[-1]]) if callable(value) else value
    return change


def _first(value: float) -> Callable[[torch.Tensor], torch.Tensor]:
    def change(tensor: torch.Tensor) -> torch.Tensor:
        out = tensor.clone()
        out.view(-1)[0] = value
        return out
    return change


# (entry, change of the loaded state, the start of the message after "Error: <checkpoint>: ")
CASES: list[tuple[str, Callable[[dict], None], str]] = [
    ("lr nan", lambda s: _group(s, "weights").__setitem__("lr", math.nan),
     "corrupt checkpoint: optimizer.param_groups[0].lr must be in [0.005, 0.05], train.learning_rate's schedule, "
     "not nan; start over with --force"),
    ("lr negative", lambda s: _group(s, "weights").__setitem__("lr", -0.05),
     "corrupt checkpoint: optimizer.param_groups[0].lr must be "),
    ("lr huge", lambda s: _group(s, "weights").__setitem__("lr", 1e30),
     "corrupt checkpoint: optimizer.param_groups[0].lr must be "),
    ("lr string", lambda s: _group(s, "weights").__setitem__("lr", "0.05"),
     "corrupt checkpoint: optimizer.param_groups[0].lr must be "),
    ("lr off the schedule", lambda s: _group(s, "weights").__setitem__("lr", 0.004),
     "does not belong to this build (optimizer.param_groups[0].lr: must be in [0.005, 0.05]"),
    ("kernels' lr not the weights'", lambda s: _group(s, "kernels").__setitem__("lr", 0.04),
     "does not belong to this build (optimizer.param_groups[1].lr: must be 0 (the warm-up) or the weights' rate, "
     "not 0.04)"),
    ("step beyond the iterations", _set(("step",), 25),
     "does not belong to this build (step: must be an integer in [0, 20] (train.iterations), not 25)"),
    ("huge step", _set(("step",), 2**70),
     "does not belong to this build (step: must be an integer in [0, 20] (train.iterations), not "
     "1180591620717411303424)"),
    ("step earlier than the history", _set(("step",), 9),
     "does not belong to this build (history: holds the steps of another run (rows at [10.0, 20.0], step 9))"),
    ("step a float", _set(("step",), 20.0), "corrupt checkpoint: step must be an integer in [0, 20]"),
    ("step a bool", _set(("step",), True), "corrupt checkpoint: step must be an integer in [0, 20]"),
    ("theta bool", _set(("model", "theta"), lambda t: t > 0), "corrupt checkpoint: model.theta is torch.bool, not torch.float32"),
    ("theta float64", _set(("model", "theta"), lambda t: t.double()),
     "corrupt checkpoint: model.theta is torch.float64, not torch.float32"),
    ("theta float16", _set(("model", "theta"), lambda t: t.half()),
     "corrupt checkpoint: model.theta is torch.float16, not torch.float32"),
    ("theta a column more", _set(("model", "theta"), lambda t: torch.cat([t, t[:, :1]], 1)),
     "does not belong to this build (model.theta: has shape "),
    ("theta transposed", _set(("model", "theta"), lambda t: t.t().contiguous()),
     "does not belong to this build (model.theta: has shape "),
    ("theta nan", _set(("model", "theta"), _first(math.nan)), "corrupt checkpoint: model.theta holds non-finite values"),
    ("theta huge weight", _set(("model", "theta"), _first(1e20)),
     "corrupt checkpoint: model.theta is not a posterior training can reach: weight_mean holds values beyond 1e+15"),
    ("theta an array", _set(("model", "theta"), lambda t: t.numpy()),
     "corrupt checkpoint: model.theta must be a tensor, not ndarray"),
    ("prior positions moved", _set(("model", "prior_positions"), lambda t: t + 1000),
     "does not belong to this build (model.prior_positions: differs from this build's"),
    ("radius grown", _set(("model", "hinge_radius"), lambda t: t * 1e6),
     "does not belong to this build (model.hinge_radius: differs from this build's"),
    ("bias changed", _set(("model", "bias_mean"), lambda t: t + 1),
     "does not belong to this build (model.bias_mean: differs from this build's"),
    ("buffer missing", lambda s: s["model"].pop("gamma_rate"), "does not belong to this build (model: lacks gamma_rate)"),
    ("buffer extra", _set(("model", "extra"), torch.zeros(3)), "corrupt checkpoint: model.extra is not an entry"),
    ("adam step count", lambda s: _moments(s).__setitem__("step", torch.tensor(1e9)),
     "does not belong to this build (optimizer.state.0.step: is 1e+09, not the 20 steps"),
    ("adam kernel steps beyond the step", lambda s: s["optimizer"]["state"][1].__setitem__("step", torch.tensor(21.0)),
     "does not belong to this build (optimizer.state.1.step: is 21, not 1 to 20 steps"),
    ("adam step float64", lambda s: _moments(s).__setitem__("step", torch.tensor(20.0, dtype=torch.float64)),
     "corrupt checkpoint: optimizer.state.0.step is torch.float64, not torch.float32"),
    ("adam moments negative", lambda s: _moments(s).__setitem__("exp_avg_sq", -_moments(s)["exp_avg_sq"] - 1),
     "corrupt checkpoint: optimizer.state.0.exp_avg_sq holds negative values"),
    ("adam moment runaway", lambda s: _moments(s).__setitem__("exp_avg", _first(1e30)(_moments(s)["exp_avg"])),
     "corrupt checkpoint: optimizer.state.0.exp_avg exceeds 8 sqrt(exp_avg_sq)"),
    ("adam moment shape", lambda s: _moments(s).__setitem__("exp_avg", torch.zeros(3)),
     "does not belong to this build (optimizer.state.0.exp_avg: has shape (3,)"),
    ("adam moment nan", lambda s: _moments(s).__setitem__("exp_avg_sq", _moments(s)["exp_avg_sq"] * math.nan),
     "corrupt checkpoint: optimizer.state.0.exp_avg_sq holds non-finite values"),
    ("adam group missing", lambda s: s["optimizer"]["state"].pop(1),
     "does not belong to this build (optimizer.state.1: lacks the moments of group kernels, which stepped by step "
     "20)"),
    ("adam group extra", lambda s: s["optimizer"]["state"].__setitem__(5, dict(_moments(s))),
     "does not belong to this build (optimizer.state.5: is not a group of this build)"),
    ("huge table offsets", _set(("table_offsets",), lambda t: t + 1e9),
     "corrupt checkpoint: table_offsets put hinges "),
    ("table offsets float64", _set(("table_offsets",), lambda t: t.double()),
     "corrupt checkpoint: table_offsets is torch.float64, not torch.float32"),
    ("table slack widened", _set(("table_slack",), lambda t: t * 10),
     "does not belong to this build (table_slack: differs from this build's"),
    ("history a row short", _set(("history",), lambda h: h[:-1]),
     "does not belong to this build (history: holds the steps of another run (rows at [10.0], step 20))"),
    ("history rows out of order", _set(("history",), lambda h: h[::-1].copy()),
     "does not belong to this build (history: holds the steps of another run"),
    ("history nan", _set(("history",), lambda h: np.where(np.arange(h.size).reshape(h.shape) == 5, np.nan, h)),
     "corrupt checkpoint: history holds non-finite or inconsistent values"),
    ("history edited", _set(("history",), lambda h: h + np.array([0.0, 1.0, 0.0, 0.0])),
     "corrupt checkpoint: history holds non-finite or inconsistent values"),
    ("history float32", _set(("history",), lambda h: h.astype(np.float32)),
     "corrupt checkpoint: history must be a (T, 4) float64 array"),
    ("points", _set(("n",), lambda n: n + 1), "does not belong to this build (n: it was trained on "),
    ("unknown entry", _set(("extra",), 1), "corrupt checkpoint: extra is not an entry of a checkpoint"),
    ("per-parameter layout", lambda s: s["model"].__setitem__("weight_mean", s["model"].pop("theta")),
     "does not belong to this build (model: lacks theta)"),
]


@pytest.mark.parametrize("name,change,start", CASES, ids=[c[0] for c in CASES])
def test_a_tampered_checkpoint_entry_is_refused_naming_it(finished_build: Path, fault_world: Path, tmp_path: Path,
                                                          name: str, change: Callable[[dict], None], start: str) -> None:
    out = _copy(finished_build, tmp_path)
    state = load_checkpoint(out / "checkpoint.npz")
    change(state)
    save_checkpoint(out / "checkpoint.npz", state)
    _refused(out, fault_world, start)


MIDWAY_CASES: list[tuple[str, Callable[[dict], None], str]] = [
    ("kernels moved in the warm-up", lambda s: s["model"]["theta"][4].add_(0.5),  # a log gamma row
     "does not belong to this build (model.theta: rows of kernels changed though they were never trained)"),
    ("kernel moments in the warm-up", lambda s: s["optimizer"]["state"].__setitem__(1, dict(_moments(s))),
     "does not belong to this build (optimizer.state.1.exp_avg: has shape "),
    ("kernel rate in the warm-up", lambda s: _group(s, "kernels").__setitem__("lr", _group(s, "weights")["lr"]),
     "does not belong to this build (optimizer.state.1: lacks the moments of group kernels, which stepped by step "
     "13)"),
    ("step beyond the history", _set(("step",), 21),
     "does not belong to this build (history: holds the steps of another run (rows at [10.0], step 21))"),
    ("a step more than the weights took", _set(("step",), 14),
     "does not belong to this build (optimizer.state.0.step: is 13, not the 14 steps group weights"),
]


@pytest.mark.parametrize("name,change,start", MIDWAY_CASES, ids=[c[0] for c in MIDWAY_CASES])
def test_a_midway_checkpoint_must_match_its_step(midway_build: Path, fault_world: Path, tmp_path: Path, name: str,
                                                 change: Callable[[dict], None], start: str) -> None:
    out = _copy(midway_build, tmp_path)
    state = load_checkpoint(out / "checkpoint.npz")
    change(state)
    save_checkpoint(out / "checkpoint.npz", state)
    _refused(out, fault_world, start)


def test_a_checkpoint_of_other_settings_is_refused(fault_world: Path, tmp_path: Path, midway_build: Path) -> None:
    # The same samples and hinges, another learning rate: the checkpoint's rates are not on this
    # build's schedule, though every shape fits.
    other = tmp_path / "other"
    config = tmp_path / "c.yaml"
    config.write_text("train:\n  learning_rate: 0.5\n")
    assert invoke("build", fault_world, "-o", other, *FAULT_FAST[2:], "--iterations", "40",
                  "--config", config).exit_code == 0
    out = _copy(midway_build, tmp_path / "mine")
    shutil.copy(other / "checkpoint.npz", out / "checkpoint.npz")
    _refused(out, fault_world, "does not belong to this build (optimizer.param_groups[0].lr: must be in [0.005, 0.05], "
                               "train.learning_rate's schedule, not 0.")


def test_an_extra_zip_bomb_entry_is_refused_unread(finished_build: Path, fault_world: Path, tmp_path: Path) -> None:
    out = _copy(finished_build, tmp_path)
    path = out / "checkpoint.npz"
    bomb = zipfile.ZipInfo("bomb.npy")
    bomb.compress_type = zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(path, "a") as archive, archive.open(bomb, "w") as handle:
        chunk = bytes(1 << 20)
        for _ in range(256):  # 256 MB of zeros, about 250 kB on disk
            handle.write(chunk)
    assert path.stat().st_size < 2 << 20
    import tracemalloc

    tracemalloc.start()
    line = _refused(out, fault_world, "corrupt checkpoint: entry 'bomb.npy' is not part of the checkpoint")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 64 << 20 and line.endswith("(its skeleton does not name it)")


TENSORS = ("model.theta", "model.prior_positions", "model.hinge_spacing", "model.gamma_rate", "table_offsets",
           "table_slack", "optimizer.state.0.exp_avg", "optimizer.state.0.exp_avg_sq", "optimizer.state.1.step")


def _entry(state: dict, dotted: str) -> tuple[dict, Any]:
    node: Any = state
    *heads, last = dotted.split(".")
    for key in heads:
        node = node[int(key) if key.isdigit() else key]
    return node, int(last) if last.isdigit() else last


@SETTINGS
@given(st.sampled_from(TENSORS), st.sampled_from(["dtype", "shape", "nan", "inf", "object"]))
def test_every_tensor_entry_must_keep_its_dtype_shape_and_finite_values(
        finished_build: Path, fault_world: Path, tmp_path: Path, dotted: str, kind: str) -> None:
    out = tmp_path / "b"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(finished_build, out)
    state = load_checkpoint(out / "checkpoint.npz")
    node, key = _entry(state, dotted)
    tensor = node[key]
    if kind == "dtype":
        node[key] = tensor.to(torch.float64 if tensor.dtype != torch.float64 else torch.float32)
    elif kind == "shape":
        node[key] = tensor.reshape(-1)[:-1].clone() if tensor.dim() else tensor.reshape(1)
    elif kind in ("nan", "inf"):
        node[key] = _first(math.nan if kind == "nan" else math.inf)(tensor)
    else:
        node[key] = [float(v) for v in tensor.reshape(-1)[:3]]
    save_checkpoint(out / "checkpoint.npz", state)
    line = _refused(out, fault_world, "")
    assert dotted in line, line
