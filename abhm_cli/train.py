"""Stochastic variational inference for the ABHM, with checkpoints and exact resume.

Every random draw is a function of (seed, step) only: the minibatch order of epoch e comes from a
generator seeded with (seed, e), the reparameterisation noise of step s from (seed, s). A checkpoint
therefore needs only the parameters, the optimiser state, the step and the neighbour table's hinge
positions, and a resumed run ends with the same posterior as an uninterrupted one.

Over 400 lines: the Trainer's state (parameters, its own Adam, the neighbour lists, the batch being
prepared on the second core, the step) is what the loop, the checkpoint / resume and the divergence
checks all read and write; apart, each would reach into the others.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from abhm_cli import interrupts
from abhm_cli.config import TrainSettings
from abhm_cli.errors import AbhmError, InputError, TrainingInterrupted
from abhm_cli.formats.checkpoint import load_checkpoint, save_checkpoint
from abhm_cli.formats.model_npz import MAX_DRIFT, MAX_LOG_GAMMA
from abhm_cli.model.abhm import ABHM, POSITION_NOISE_CAP
from abhm_cli.limits import require_memory
from abhm_cli.model.neighbours import BYTES_PER_ENTRY, HingeIndex, index_entries
from abhm_cli.progress import Progress
from abhm_cli.scan import Samples

HISTORY_EVERY = 10
SLACK_FRACTION = 0.25  # of a hinge's radius: how far a drawn position may be from the neighbour lists' one
_EPOCH_STREAM = 0x5EED0001
_NOISE_STREAM = 0x5EED0002
_POINTS_STREAM = 0x5EED0003


@dataclass
class TrainResult:
    steps: int
    seconds: float
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from: int | None = None


def _generator(stream: int, seed: int, counter: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed((stream * 1_000_003 + seed * 7_919 + counter) % (2**63 - 1))
    return g


def _param_groups(model: ABHM, lr: float) -> list[dict[str, Any]]:
    kernel = [p for n, p in model.named_parameters() if n.startswith(("position_", "log_gamma_")) and p.requires_grad]
    weights = [p for n, p in model.named_parameters() if n.startswith(("weight_", "bias_")) and p.requires_grad]
    groups: list[dict[str, Any]] = [{"params": weights, "lr": lr, "name": "weights"}]
    if kernel:
        groups.append({"params": kernel, "lr": lr, "name": "kernels"})
    return groups


class Adam:
    """Adam (Kingma & Ba) over parameter groups, as torch.optim.Adam computes it.

    Our own because torch.optim imports torch._dynamo on first use (2.5 s of every build, measured),
    and so that a group whose learning rate is 0 (the kernels during warm-up) costs nothing: its
    moments start when it starts learning. ``state_dict`` has torch's layout (state by parameter
    index: step, exp_avg, exp_avg_sq; param_groups with their parameters' indices).
    """

    def __init__(self, groups: list[dict[str, Any]], betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.param_groups = groups
        self.betas = betas
        self.eps = eps
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}

    def _params(self) -> list[torch.Tensor]:
        return [p for group in self.param_groups for p in group["params"]]

    def zero_grad(self) -> None:
        for p in self._params():
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for group in self.param_groups:
            lr = group["lr"]
            if lr == 0.0:
                continue
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state.get(p)
                if state is None:
                    state = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p),
                             "exp_avg_sq": torch.zeros_like(p)}
                    self.state[p] = state
                state["step"] += 1
                t = float(state["step"])
                state["exp_avg"].lerp_(p.grad, 1 - beta1)
                state["exp_avg_sq"].mul_(beta2).addcmul_(p.grad, p.grad, value=1 - beta2)
                denom = (state["exp_avg_sq"].sqrt() / math.sqrt(1 - beta2**t)).add_(self.eps)
                p.addcdiv_(state["exp_avg"], denom, value=-lr / (1 - beta1**t))

    def state_dict(self) -> dict[str, Any]:
        index = {p: i for i, p in enumerate(self._params())}
        return {"state": {index[p]: dict(moments) for p, moments in self.state.items()},
                "param_groups": [{"lr": g["lr"], "name": g["name"], "params": [index[p] for p in g["params"]]}
                                 for g in self.param_groups]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        params = self._params()
        groups = state["param_groups"]
        if [len(g["params"]) for g in groups] != [len(g["params"]) for g in self.param_groups]:
            raise ValueError("optimiser groups do not match the model's parameters")
        for group, stored in zip(self.param_groups, groups):
            group["lr"] = float(stored["lr"])
        loaded: dict[torch.Tensor, dict[str, torch.Tensor]] = {}
        for key, moments in state["state"].items():
            i = int(key)
            if not 0 <= i < len(params) or set(moments) != {"step", "exp_avg", "exp_avg_sq"}:
                raise ValueError(f"optimiser state {key!r} does not fit the model")
            loaded[params[i]] = {k: torch.as_tensor(v) for k, v in moments.items()}
        self.state = loaded


AUTO_MIN_STEPS = 1000
AUTO_PASSES = 10


def auto_iterations(samples: int, batch: int) -> int:
    """Steps when ``train.iterations`` is null: at least AUTO_MIN_STEPS, and AUTO_PASSES passes over the
    training samples, so a map with more data (more hinges to fit) trains proportionally longer.

    Measured on Intel (394k samples: 96 steps a pass, so 1000 steps), held-out blocks of seeds 0 / 1:
    1000 steps AUC 0.9914 / 0.9917, MNLL 0.110 / 0.121; 1500 steps 0.9920 / 0.9926, 0.106 / 0.114;
    3000 steps 0.9917 (seed 0), 0.105; the code before (3000 steps) 0.9876 / 0.9901, 0.133 / 0.127.
    """
    return max(AUTO_MIN_STEPS, math.ceil(AUTO_PASSES * samples / max(batch, 1)))


def learning_rate(settings: TrainSettings, step: int, iterations: int) -> float:
    """Exponential decay from the base rate to a tenth of it over the run's ``iterations`` steps."""
    return settings.learning_rate * 0.1 ** (step / max(iterations, 1))


# Bytes a training sample holds while training: its index in an epoch's permutation (int64), plus
# its point (explicit points) or its share of a free segment (origin, direction, length, count).
BYTES_PER_SAMPLE = 8
BYTES_PER_POINT = 12
BYTES_PER_SEGMENT = 40


def require_training_memory(model: ABHM, samples: Samples) -> None:
    """Refuse, before allocating, training that would not fit in memory: the per-sample arrays and
    the neighbour lists (estimated from the hinges' windows)."""
    points = len(samples.points)
    need = BYTES_PER_SAMPLE * len(samples) + BYTES_PER_POINT * points + BYTES_PER_SEGMENT * len(samples.free)
    require_memory(need, f"training on {len(samples):,} samples", "use fewer free samples (samples.free_per_metre, "
                   "samples.no_return_free_cap) or shorter logs (--start / --end)")
    reach = model.hinge_radius * (1 + SLACK_FRACTION)
    entries = index_entries(model.position_mean.detach(), reach)
    require_memory(entries * BYTES_PER_ENTRY, f"the neighbour lists of {model.hinges:,} hinges ({entries:,} entries)",
                   "use a coarser model.hinge_spacing or a smaller model.cutoff")


class _Batch(NamedTuple):
    step: int
    xy: torch.Tensor
    y: torch.Tensor
    table: HingeIndex   # the neighbour lists the pairs come from
    pairs: tuple[torch.Tensor, torch.Tensor]


class Trainer:
    def __init__(self, model: ABHM, samples: Samples, settings: TrainSettings, checkpoint: Path) -> None:
        if len(samples) == 0:
            raise ValueError("no training points")
        require_training_memory(model, samples)
        self.model = model
        self.settings = settings
        self.checkpoint = checkpoint
        # Index space: [0, P) are the explicit points, [P, N) the free points the segments stand for.
        self.xy = torch.as_tensor(samples.points.xy, dtype=torch.float32)
        self.y = torch.as_tensor(samples.points.occupied, dtype=torch.float32)
        free = samples.free
        self.free_scan = torch.as_tensor(free.scan, dtype=torch.int64)
        self.scan_origin = torch.as_tensor(np.stack([free.scan_x, free.scan_y], axis=1), dtype=torch.float32)
        self.free_direction = torch.as_tensor(np.stack([free.dx, free.dy], axis=1), dtype=torch.float32)
        self.free_length = torch.as_tensor(free.length, dtype=torch.float32)
        self.free_ends = torch.cumsum(torch.as_tensor(free.count, dtype=torch.int64), 0)
        self.explicit = int(self.xy.shape[0])
        self.n = len(samples)
        self.batch = min(settings.batch_size, self.n)
        self.steps_per_epoch = math.ceil(self.n / self.batch)
        self.iterations = (settings.iterations if settings.iterations is not None
                           else auto_iterations(self.n, self.batch))
        self.optimizer = Adam(_param_groups(model, settings.learning_rate))
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.table_positions = model.position_mean.detach().clone()
        self.table_slack = self._slack()
        self.table = HingeIndex(self.table_positions, model.hinge_radius + self.table_slack)
        self.rebuilds = 0
        self._pool: ThreadPoolExecutor | None = None
        self._ahead: Future[_Batch] | None = None
        self._epoch = -1
        self._perm = torch.zeros(0, dtype=torch.int64)

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self) -> None:
        """Write the training state (formats/checkpoint.md: plain arrays, no pickle), atomically
        and with Ctrl-C held off, so the checkpoint on disk is always a whole one."""
        state = {
            "step": self.step,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "table_positions": self.table_positions,
            "table_slack": self.table_slack,
            "history": history_array(self.history),
            "n": self.n,
        }
        with interrupts.deferred():
            save_checkpoint(self.checkpoint, state)

    def _checkpoint_budget(self) -> int:
        """The most bytes a checkpoint of this model can hold: parameters, Adam's two moments per
        parameter, the table positions, and room for a long loss history."""
        params = sum(t.numel() * t.element_size() for t in self.model.state_dict().values())
        return 4 * params + self.table_positions.numel() * 8 + (64 << 20)

    def load_checkpoint(self) -> None:
        """Restore the state; a checkpoint that is not one of this model's is bad input (exit 3)."""
        state = load_checkpoint(self.checkpoint, max_bytes=self._checkpoint_budget())

        def bad(why: str) -> InputError:
            return InputError(self.checkpoint, f"does not belong to this build ({why}); start over with --force")

        needed = {"step", "model", "optimizer", "table_positions", "history", "n"}
        if not isinstance(state, dict) or not needed <= set(state):
            raise bad("it lacks the training state")
        if state["n"] != self.n:
            raise bad(f"it was trained on {state['n']} points, these are {self.n}")
        step = state["step"]
        if not (isinstance(step, int) and not isinstance(step, bool) and step >= 0):
            raise bad(f"step {step!r}")
        history = np.asarray(state["history"]) if isinstance(state["history"], np.ndarray) else None
        if history is None or history.dtype != np.float64 or history.ndim != 2 or history.shape[1] != 4:
            raise bad("its loss history is malformed")
        positions = state["table_positions"]
        if not (isinstance(positions, torch.Tensor) and positions.shape == self.table_positions.shape
                and positions.dtype == self.table_positions.dtype):
            raise bad("its neighbour table does not match the hinges")
        slack = state.get("table_slack")
        if not (isinstance(slack, torch.Tensor) and slack.shape == self.table_slack.shape
                and slack.dtype == self.table_slack.dtype):
            raise bad("its neighbour slack does not match the hinges")
        try:
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as exc:
            raise bad(str(exc).splitlines()[0]) from None
        # load_state_dict checks the parameters' shapes, not the optimiser moments': check them here,
        # and that everything is finite, so a tampered file fails now and not in the first step.
        for param, moments in self.optimizer.state.items():
            for key, value in moments.items():
                if not isinstance(value, torch.Tensor) or (key != "step" and value.shape != param.shape):
                    raise bad(f"optimiser state {key!r} does not fit its parameter")
                if not bool(torch.isfinite(value).all()):
                    raise bad(f"non-finite optimiser state {key!r}")
        if not all(bool(torch.isfinite(t).all()) for t in self.model.state_dict().values()) \
                or not np.all(np.isfinite(history)) or not bool(torch.isfinite(positions).all()) \
                or not bool(torch.isfinite(slack).all()):
            raise bad("non-finite values")
        self.step = step
        self.history = [dict(zip(("step", "elbo", "nll", "kl"), map(float, row))) for row in history]
        self.table_positions = positions
        self.table_slack = slack
        self.table = HingeIndex(self.table_positions, self.model.hinge_radius + self.table_slack)

    # -- one step ------------------------------------------------------------------------------
    def _batch_indices(self, step: int) -> torch.Tensor:
        epoch, offset = divmod(step, self.steps_per_epoch)
        if epoch != self._epoch:
            self._perm = torch.randperm(self.n, generator=_generator(_EPOCH_STREAM, self.settings.seed, epoch))
            self._epoch = epoch
        return self._perm[offset * self.batch : (offset + 1) * self.batch]

    def _points(self, idx: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Coordinates and labels of a minibatch; free points are drawn afresh along their segments."""
        explicit = idx < self.explicit
        if bool(explicit.all()):
            return self.xy[idx], self.y[idx]
        xy = torch.empty(idx.shape[0], 2)
        y = torch.zeros(idx.shape[0])
        xy[explicit] = self.xy[idx[explicit]]
        y[explicit] = self.y[idx[explicit]]
        segment = torch.searchsorted(self.free_ends, idx[~explicit] - self.explicit, right=True)
        d = torch.rand(segment.shape[0], generator=generator) * self.free_length[segment]
        xy[~explicit] = self.scan_origin[self.free_scan[segment]] + d[:, None] * self.free_direction[segment]
        return xy, y

    def _set_learning_rates(self, step: int) -> None:
        warm = step < int(self.settings.warmup_fraction * self.iterations)
        lr = learning_rate(self.settings, step, self.iterations)
        for group in self.optimizer.param_groups:
            group["lr"] = 0.0 if (group["name"] == "kernels" and warm) else lr

    def _slack(self) -> torch.Tensor:
        """Per hinge, how far its sampled position may stray from where the neighbour lists put it."""
        if not self.model.learn_positions:
            return torch.zeros_like(self.model.hinge_radius)
        return SLACK_FRACTION * self.model.hinge_radius

    def _neighbours(self) -> HingeIndex:
        """The neighbour lists, rebuilt around the posterior means when a mean has moved so far that a
        draw (at most POSITION_NOISE_CAP radii from it) could leave the slack: every point's candidates
        then hold every hinge whose window can contain it, at every step."""
        if self.model.learn_positions:
            mean = self.model.position_mean.detach()
            moved = (mean - self.table_positions).abs().max(dim=1).values
            if bool((moved > self.table_slack - POSITION_NOISE_CAP * self.model.hinge_radius).any()):
                self.table_positions = mean.clone()
                self.table = HingeIndex(self.table_positions, self.model.hinge_radius + self.table_slack)
                self.rebuilds += 1
        return self.table

    def _batch(self, step: int, index: HingeIndex) -> _Batch:
        """The minibatch of ``step`` and its neighbour pairs under ``index``: a function of the seed,
        the step and the index only, so it can be prepared while the step before runs."""
        xy, y = self._points(self._batch_indices(step), _generator(_POINTS_STREAM, self.settings.seed, step))
        return _Batch(step, xy, y, index, index.pairs(xy))

    def _next_batch(self, step: int) -> _Batch:
        """The batch of ``step``: the one prepared ahead when it was made for this step and the current
        neighbour lists, else made now; then the next one is started in the background."""
        index = self._neighbours()
        ready = self._ahead.result() if self._ahead is not None else None
        self._ahead = None
        if ready is None or ready.step != step:
            ready = self._batch(step, index)
        elif ready.table is not index:  # the lists were rebuilt since: same points, new pairs
            ready = _Batch(step, ready.xy, ready.y, index, index.pairs(ready.xy))
        if self._pool is not None and step + 1 < self.iterations:
            self._ahead = self._pool.submit(self._batch, step + 1, index)
        return ready

    def run_step(self) -> dict[str, float]:
        step = self.step
        noise = _generator(_NOISE_STREAM, self.settings.seed, step)
        table, _ = self.model.hinge_table(noise)
        batch = self._next_batch(step)
        mean, var = self.model.logit_moments(batch.xy, batch.pairs, table=table)
        logits = mean + var.sqrt() * torch.randn(mean.shape, generator=noise)
        nll = torch.nn.functional.binary_cross_entropy_with_logits(logits, batch.y, reduction="mean")
        kl = self.model.kl() / self.n
        loss = nll + kl
        self._set_learning_rates(step)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.step = step + 1
        return {"step": float(self.step), "elbo": -loss.item(), "nll": nll.item(), "kl": kl.item()}

    @contextlib.contextmanager
    def running(self, prefetch: bool | None = None) -> Iterator[None]:
        """How steps run: with ``train.threads`` 0 (auto) on a machine with two or more cores, one torch
        thread runs the step while a second core prepares the next batch (its points and neighbour
        pairs). A step's ops are too small for torch's own threads to pay (measured on Intel: 12.6 ms a
        step this way, 17.3 with one torch thread alone, 14.2 with two); results are the same either way.
        ``prefetch``: whether to use that second thread (None: when there are two cores or more; a tiled
        build's workers, one core each, do not: abhm_cli/distributed.py)."""
        cores = os.cpu_count() or 1
        threads = self.settings.threads or (1 if cores > 1 else 0)
        previous = torch.get_num_threads()
        if threads:
            torch.set_num_threads(threads)
        if prefetch is None:
            prefetch = cores > 1
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="abhm-batch") if prefetch else None
        try:
            yield
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool, self._ahead = None, None
            torch.set_num_threads(previous)

    def train(self, progress: Progress | None = None, resume: bool = False,
              prefetch: bool | None = None) -> TrainResult:
        """``prefetch``: see ``running``."""
        resumed_from = None
        if resume and self.checkpoint.exists():
            self.load_checkpoint()
            resumed_from = self.step
        start = time.monotonic()
        if progress:
            progress.begin(self.step)
        # The first Ctrl-C only raises a flag: the step in flight completes, so the checkpoint is
        # consistent; a second one stops at once (abhm_cli.interrupts).
        interrupted = threading.Event()
        try:
            with self.running(prefetch), interrupts.soft(interrupted.set):
                while self.step < self.iterations and not interrupted.is_set():
                    record = self.run_step()
                    check_divergence(self, record)
                    if self.step % HISTORY_EVERY == 0 or self.step == self.iterations:
                        self.history.append(record)
                    if progress:
                        progress.update(self.step, record["elbo"], self.batch)
                    if self.step % self.settings.checkpoint_every == 0:
                        self.save_checkpoint()
        finally:
            if progress:
                progress.close()
        self.save_checkpoint()
        if interrupted.is_set():
            raise TrainingInterrupted(self.step, self.checkpoint)
        return TrainResult(self.step, time.monotonic() - start, self.history, resumed_from)


# -- divergence ------------------------------------------------------------------------------------
# Beyond these the optimisation has run away: no sensible posterior has weights of a million or
# hinges tens of kernel radii from where they started (see formats/model_npz.py, which refuses the same).
MAX_WEIGHT = 1e6


class TrainingDiverged(AbhmError):
    """The optimisation ran away (non-finite loss or parameters, runaway magnitudes): exit 1."""


def likely_setting(settings: TrainSettings) -> str:
    """What to change, as a user would be told: the learning rate first, then the priors."""
    lr = settings.learning_rate
    if lr > 0.5:
        return f"train.learning_rate {lr:g} is far above the default 0.05: lower it"
    return (f"lower train.learning_rate (now {lr:g}), or check model.priors (weight_var, lengthscale, "
            f"gamma_shape, position_var)")


def check_divergence(trainer: Trainer, record: dict[str, float]) -> None:
    """Stop training that diverged, before it is checkpointed or written as a model."""
    model = trainer.model
    step = trainer.step

    def stop(what: str, advice: str | None = None) -> None:
        raise TrainingDiverged(None, f"training diverged at step {step}: {what}; "
                                     f"{advice or likely_setting(trainer.settings)}. No model was written.")

    bad = {k: v for k, v in record.items() if isinstance(v, float) and not math.isfinite(v)}
    if bad:  # whatever the step reports (ELBO, NLL, KL, ...), all of it must stay finite
        name, value = next(iter(bad.items()))
        stop(f"the {'ELBO' if name == 'elbo' else name} became {value:g}")
    with torch.no_grad():
        for name, param in model.named_parameters():
            if not bool(torch.isfinite(param).all()):
                stop(f"{name} holds non-finite values")
        if float(model.weight_mean.abs().max()) > MAX_WEIGHT or float(model.bias_mean.abs()) > MAX_WEIGHT:
            stop(f"weights grew beyond {MAX_WEIGHT:g}",
                 f"lower train.learning_rate (now {trainer.settings.learning_rate:g}) or model.priors.weight_var "
                 f"(now {model.priors.weight_var:g})")
        if model.learn_positions:
            drift = float((model.position_mean - model.prior_positions).abs().max())
            allowed = MAX_DRIFT * (math.sqrt(float(model.prior_position_var.max())) + model.radius)
            if drift > allowed:
                stop(f"hinges flew apart (up to {drift:.3g} m from where they started)",
                     f"lower train.learning_rate (now {trainer.settings.learning_rate:g}) or "
                     f"model.priors.position_var, or use --freeze-positions")
        if model.learn_lengthscales and float(model.log_gamma_mean.max()) > MAX_LOG_GAMMA:
            stop("lengthscales collapsed towards zero",
                 f"lower train.learning_rate (now {trainer.settings.learning_rate:g}) or check "
                 f"model.priors.lengthscale and gamma_shape")


def history_array(history: list[dict[str, float]]) -> np.ndarray:
    return np.array([[h["step"], h["elbo"], h["nll"], h["kl"]] for h in history], dtype=np.float64).reshape(-1, 4)
