"""Stochastic variational inference for the ABHM, with checkpoints and exact resume.

Every random draw is a function of (seed, step) only: the minibatch order of epoch e comes from a
generator seeded with (seed, e), the reparameterisation noise of step s from (seed, s). A checkpoint
therefore needs only the parameters, the optimiser state, the step and the neighbour table's hinge
positions, and a resumed run ends with the same posterior as an uninterrupted one.

Over 400 lines: the Trainer's state (parameters, its own Adam, the neighbour lists, the batch being
prepared on the second core, the step) is what the loop, the checkpoint / resume, the validation of a
checkpoint before it is resumed from and the divergence checks all read and write; apart, each would
reach into the others.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

import numpy as np
import torch

from abhm_cli import interrupts
from abhm_cli.config import TrainSettings
from abhm_cli.errors import AbhmError, InputError, TrainingInterrupted
from abhm_cli.formats.checkpoint import load_checkpoint, save_checkpoint
from abhm_cli.formats.model_npz import MAX_DRIFT, MAX_LOG_GAMMA, check_posterior
from abhm_cli.model.abhm import ABHM, PARAMETER_NAMES, POSITION_NOISE_CAP, posterior_arrays
from abhm_cli.model.elbo import HingeConstants, elbo_gradient, kl_term, touched_hinges
from abhm_cli.limits import require_memory
from abhm_cli.model.neighbours import BYTES_PER_ENTRY, HingeIndex, index_entries
from abhm_cli.progress import Progress
from abhm_cli.scan import Samples

HISTORY_EVERY = 10
# Of a hinge's radius: how far a drawn position may be from where the neighbour lists put it. Wider
# lists give more candidate pairs (x1.44 from 0.25) but far fewer rebuilds, which grow faster than the
# hinges (a sort of every (cell, hinge) entry): on Intel 4 instead of 31 a build at 69k grid hinges
# (x1.43 a step for 4x the hinges against x1.82 at 0.25), the default 17.8k-hinge build as fast.
SLACK_FRACTION = 0.5
_EPOCH_STREAM = 0x5EED0001
_NOISE_STREAM = 0x5EED0002
_POINTS_STREAM = 0x5EED0003


@dataclass
class TrainResult:
    steps: int
    seconds: float
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from: int | None = None
    rebuilds: int = 0  # of the neighbour lists, in this run


def _generator(stream: int, seed: int, counter: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed((stream * 1_000_003 + seed * 7_919 + counter) % (2**63 - 1))
    return g


# torch's own fused Adam step (a private op, so looked up rather than assumed).
_FUSED_ADAM = getattr(torch, "_fused_adam_", None)


class Adam:
    """Adam (Kingma & Ba) over row blocks of one parameter array, as torch.optim.Adam computes it.

    Our own because torch.optim imports torch._dynamo on first use (2.5 s of every build, measured),
    because the gradient is computed by hand (model/elbo.py) and because a block (``ABHM.trainable_rows``:
    weights, kernels) is contiguous, so each update is one op over it. A group whose learning rate is
    0 (the kernels during warm-up) costs nothing: its moments start when it starts learning.
    ``state_dict``: state by group index (step, exp_avg, exp_avg_sq), and the groups.

    The update is torch's fused CPU Adam kernel where the installed torch has it (what
    ``torch.optim.Adam(fused=True)`` calls): one pass over the block instead of seven ops, 0.43 against
    2.6 ms for 69k hinges (it runs over every hinge at every step); the op-by-op form otherwise.
    """

    fused = True

    def __init__(self, param: torch.Tensor, groups: dict[str, slice], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.param = param
        self.param_groups: list[dict[str, Any]] = [{"name": name, "rows": rows, "lr": lr}
                                                   for name, rows in groups.items()]
        self.betas = betas
        self.eps = eps
        self.state: dict[int, dict[str, torch.Tensor]] = {}

    def block(self, index: int) -> torch.Tensor:
        return self.param.data[self.param_groups[index]["rows"]]

    @torch.no_grad()
    def step(self, grad: torch.Tensor) -> None:
        beta1, beta2 = self.betas
        for i, group in enumerate(self.param_groups):
            lr = group["lr"]
            if lr == 0.0:
                continue
            p, g = self.block(i), grad[group["rows"]]
            state = self.state.get(i)
            if state is None:
                state = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}
                self.state[i] = state
            state["step"] += 1
            if _FUSED_ADAM is not None and self.fused:
                _FUSED_ADAM([p], [g], [state["exp_avg"]], [state["exp_avg_sq"]], [], [state["step"]], lr=lr,
                            beta1=beta1, beta2=beta2, weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)
                continue
            t = float(state["step"])
            state["exp_avg"].lerp_(g, 1 - beta1)
            state["exp_avg_sq"].mul_(beta2).addcmul_(g, g, value=1 - beta2)
            denom = (state["exp_avg_sq"].sqrt() / math.sqrt(1 - beta2**t)).add_(self.eps)
            p.addcdiv_(state["exp_avg"], denom, value=-lr / (1 - beta1**t))

    def state_dict(self) -> dict[str, Any]:
        return {"state": {i: dict(moments) for i, moments in self.state.items()},
                "param_groups": [{"lr": g["lr"], "name": g["name"], "rows": [g["rows"].start, g["rows"].stop]}
                                 for g in self.param_groups]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        groups = state["param_groups"]
        mine = [(g["name"], [g["rows"].start, g["rows"].stop]) for g in self.param_groups]
        if [(g["name"], list(g["rows"])) for g in groups] != mine:
            raise ValueError("optimiser groups do not match the model's parameters")
        loaded: dict[int, dict[str, torch.Tensor]] = {}
        for key, moments in state["state"].items():
            i = int(key)
            if not 0 <= i < len(self.param_groups) or set(moments) != {"step", "exp_avg", "exp_avg_sq"}:
                raise ValueError(f"optimiser state {key!r} does not fit the model")
            loaded[i] = {k: torch.as_tensor(v) for k, v in moments.items()}
            for k, value in loaded[i].items():  # the fused kernel wants exactly these shapes and dtypes
                if value.dtype != torch.float32 or value.shape != (() if k == "step" else self.block(i).shape):
                    raise ValueError(f"optimiser state {k!r} does not fit its parameters")
        for group, stored in zip(self.param_groups, groups):
            group["lr"] = float(stored["lr"])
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
                   "samples.min_free_per_beam, samples.no_return_free_cap) or shorter logs (--start / --end)")
    reach = model.hinge_radius * (1 + SLACK_FRACTION)
    entries = index_entries(model.position_mean.detach(), reach)
    require_memory(entries * BYTES_PER_ENTRY, f"the neighbour lists of {model.hinges:,} hinges ({entries:,} entries)",
                   "use a coarser model.hinge_spacing or a smaller model.cutoff")


# Bytes a (point, candidate hinge) pair of a step holds: its indices, offsets and window test, the
# prepared next batch's pairs; and per kernel of the hinge, its parameters, features and gradient
# terms (measured: 58-62 bytes a pair and kernel at 8 and 32 aggregated kernels).
BYTES_PER_PAIR = 144
BYTES_PER_PAIR_KERNEL = 64


def require_step_memory(model: ABHM, batch: int, table: HingeIndex) -> None:
    """Refuse a training step that would not fit in memory: every point of a minibatch pairs with at
    most ``table.width`` candidate hinges (the widest cell list of each level), each of R kernels."""
    r = model.kernels_per_hinge
    need = batch * table.width * (BYTES_PER_PAIR + BYTES_PER_PAIR_KERNEL * r)
    kernels = f" x {r} kernels" if r > 1 else ""
    require_memory(need, f"a training step ({batch:,} points x up to {table.width:,} candidate hinges{kernels})",
                   "use a smaller train.batch_size or model.cutoff" + (", fewer or shorter "
                   "model.aggregation_lengthscales" if r > 1 else ", or a shorter model.priors.lengthscale"))


class _Batch(NamedTuple):
    step: int
    xy: torch.Tensor
    y: torch.Tensor
    table: HingeIndex   # the neighbour lists the pairs come from
    point: torch.Tensor
    local: torch.Tensor    # each pair's hinge as an index into touched
    touched: torch.Tensor  # the hinges the pairs hold


def _make_batch(step: int, xy: torch.Tensor, y: torch.Tensor, table: HingeIndex) -> _Batch:
    point, hinge = table.pairs(xy)
    touched, local = touched_hinges(hinge, table.count)
    return _Batch(step, xy, y, table, point, local, touched)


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
        self.optimizer = Adam(model.theta, model.trainable_rows(), settings.learning_rate)
        self.constants = HingeConstants.of(model)
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.table_offsets = model.theta.detach()[model.rows.position_offset].clone()
        self.table_slack = self._slack()
        self._set_limits()
        self.table = self._build_lists(self.table_offsets)
        require_step_memory(model, self.batch, self.table)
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
            "table_offsets": self.table_offsets,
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
        return 4 * params + self.table_offsets.numel() * 8 + (64 << 20)

    def load_checkpoint(self) -> None:
        """Restore the state; a checkpoint that is not one of this model's, or holds anything this
        build's training could not have written (``check_state``), is bad input (exit 3)."""
        state = load_checkpoint(self.checkpoint, max_bytes=self._checkpoint_budget())
        check_state(self, state)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = state["step"]
        self.history = [dict(zip(("step", "elbo", "nll", "kl"), map(float, row))) for row in state["history"]]
        self.table_offsets = state["table_offsets"]
        self.table_slack = state["table_slack"]
        self._set_limits()
        self.table = self._build_lists(self.table_offsets)
        require_step_memory(self.model, self.batch, self.table)
        self.constants = HingeConstants.of(self.model)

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
            offsets = self.model.theta.detach()[self.model.rows.position_offset]
            moved = (offsets - self.table_offsets).abs_()  # in spacings, per axis
            if bool((torch.maximum(moved[0], moved[1]) > self._move_limit).any()):
                self.table_offsets = offsets.clone()
                self.table = self._build_lists(self.table_offsets)
                self.rebuilds += 1
        return self.table

    def _build_lists(self, offsets: torch.Tensor) -> HingeIndex:
        """Neighbour lists at the hinge positions of ``offsets`` (2, M)."""
        model = self.model
        positions = model.prior_positions + model.hinge_spacing[:, None] * offsets.t()
        return HingeIndex(positions, model.hinge_radius + self.table_slack)

    def _set_limits(self) -> None:
        """How far (in spacings, on either axis) a mean may move from the lists' position before a draw
        could leave the slack."""
        model = self.model
        self._move_limit = (self.table_slack - POSITION_NOISE_CAP * model.hinge_radius) / model.hinge_spacing

    def _batch(self, step: int, index: HingeIndex) -> _Batch:
        """The minibatch of ``step`` and its neighbour pairs under ``index``: a function of the seed,
        the step and the index only, so it can be prepared while the step before runs."""
        xy, y = self._points(self._batch_indices(step), _generator(_POINTS_STREAM, self.settings.seed, step))
        return _make_batch(step, xy, y, index)

    def _next_batch(self, step: int) -> _Batch:
        """The batch of ``step``: the one prepared ahead when it was made for this step and the current
        neighbour lists, else made now; then the next one is started in the background."""
        index = self._neighbours()
        ready = self._ahead.result() if self._ahead is not None else None
        self._ahead = None
        if ready is None or ready.step != step:
            ready = self._batch(step, index)
        elif ready.table is not index:  # the lists were rebuilt since: same points, new pairs
            ready = _make_batch(step, ready.xy, ready.y, index)
        if self._pool is not None and step + 1 < self.iterations:
            self._ahead = self._pool.submit(self._batch, step + 1, index)
        return ready

    def run_step(self) -> dict[str, float]:
        step = self.step
        noise = _generator(_NOISE_STREAM, self.settings.seed, step)
        # The KL part runs over every hinge, not over the batch: on the second core, beside the kernel
        # sum and before the next batch is prepared (69k hinges: 1000 steps in 10 s instead of 12).
        kl = self._pool.submit(kl_term, self.model, self.constants, self.n) if self._pool is not None else None
        batch = self._next_batch(step)
        nll, kl_value, grad = elbo_gradient(self.model, self.constants, self.n, batch.xy, batch.y, batch.point,
                                            batch.local, batch.touched, noise, kl)
        self._set_learning_rates(step)
        self.optimizer.step(grad)
        self.step = step + 1
        record = {"nll": nll.item(), "kl": kl_value.item()}
        return {"step": float(self.step), "elbo": -(record["nll"] + record["kl"]), **record}

    @contextlib.contextmanager
    def running(self, prefetch: bool | None = None) -> Iterator[None]:
        """How steps run: with ``train.threads`` 0 (auto) on a machine with two or more cores, one torch
        thread runs the step while a second core computes the KL part of its gradient and prepares the
        next batch (its points and neighbour pairs). A step's ops are too small for torch's own threads
        to pay (measured on Intel before the KL moved there: 12.6 ms a step this way, 17.3 with one torch
        thread alone, 14.2 with two); results are the same either way.
        ``prefetch``: whether to use that second thread (None: when there are two cores or more; a tiled
        build's workers, one core each, do not: abhm_cli/distributed.py)."""
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        # more threads than the CPUs this process may use (a batch scheduler's allotment) only contend
        threads = min(self.settings.threads, cores) if self.settings.threads else (1 if cores > 1 else 0)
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
                    check_divergence(self, record, parameters=self.step % HISTORY_EVERY == 0
                                     or self.step % self.settings.checkpoint_every == 0)
                    if self.step % HISTORY_EVERY == 0 or self.step == self.iterations:
                        self.history.append(record)
                    if progress:
                        progress.update(self.step, record["elbo"], self.batch)
                    if self.step % self.settings.checkpoint_every == 0:
                        self.save_checkpoint()
        finally:
            if progress:
                progress.close()
        check_parameters(self)
        self.save_checkpoint()
        if interrupted.is_set():
            raise TrainingInterrupted(self.step, self.checkpoint)
        return TrainResult(self.step, time.monotonic() - start, self.history, resumed_from, self.rebuilds)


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


def _stop(trainer: Trainer, what: str, advice: str | None = None) -> NoReturn:
    raise TrainingDiverged(None, f"training diverged at step {trainer.step}: {what}; "
                                 f"{advice or likely_setting(trainer.settings)}. No model was written.")


def check_divergence(trainer: Trainer, record: dict[str, float], parameters: bool = True) -> None:
    """Stop training that diverged, before it is checkpointed or written as a model.

    The step's record is checked at every step: its KL covers every learned parameter, so a
    non-finite one shows there at once. ``parameters``: also check their magnitudes
    (``check_parameters``), which a step can only move by about the learning rate; the trainer does
    that every HISTORY_EVERY steps, before every checkpoint and at the end (a pass over every hinge
    at every step cost 2.7 ms a step for 69k hinges)."""
    bad = {k: v for k, v in record.items() if isinstance(v, float) and not math.isfinite(v)}
    if bad:  # whatever the step reports (ELBO, NLL, KL, ...), all of it must stay finite
        check_parameters(trainer)  # names the parameter where one holds the non-finite values
        name, value = next(iter(bad.items()))
        _stop(trainer, f"the {'ELBO' if name == 'elbo' else name} became {value:g}")
    if parameters:
        check_parameters(trainer)


def check_parameters(trainer: Trainer) -> None:
    """Stop training whose parameters are non-finite or have run away (see ``check_divergence``)."""
    model = trainer.model
    with torch.no_grad():
        theta, rows = model.theta, model.rows
        if not (bool(torch.isfinite(theta).all()) and math.isfinite(float(model.bias_mean))
                and math.isfinite(float(model.bias_rho))):
            for name in (*PARAMETER_NAMES, "bias_mean", "bias_rho"):
                values = theta[getattr(rows, name)] if name in PARAMETER_NAMES else getattr(model, name)
                if not bool(torch.isfinite(values).all()):
                    _stop(trainer, f"{name} holds non-finite values")
        weights = theta[rows.weight_mean]
        if float(weights.abs().max()) > MAX_WEIGHT or float(model.bias_mean.abs()) > MAX_WEIGHT:
            _stop(trainer, f"weights grew beyond {MAX_WEIGHT:g}",
                  f"lower train.learning_rate (now {trainer.settings.learning_rate:g}) or model.priors.weight_var "
                  f"(now {model.priors.weight_var:g})")
        if model.learn_positions:
            drift = float((theta[rows.position_offset] * model.hinge_spacing).abs().max())
            allowed = MAX_DRIFT * (math.sqrt(float(model.prior_position_var.max())) + model.radius)
            if drift > allowed:
                _stop(trainer, f"hinges flew apart (up to {drift:.3g} m from where they started)",
                      f"lower train.learning_rate (now {trainer.settings.learning_rate:g}) or "
                      f"model.priors.position_var, or use --freeze-positions")
        if model.learn_lengthscales and float(theta[rows.log_gamma_mean].max()) > MAX_LOG_GAMMA:
            _stop(trainer, "lengthscales collapsed towards zero",
                  f"lower train.learning_rate (now {trainer.settings.learning_rate:g}) or check "
                  f"model.priors.lengthscale and gamma_shape")


def history_array(history: list[dict[str, float]]) -> np.ndarray:
    return np.array([[h["step"], h["elbo"], h["nll"], h["kl"]] for h in history], dtype=np.float64).reshape(-1, 4)


# -- resume: what a checkpoint must hold --------------------------------------------------------
# What ``build --resume`` accepts of a checkpoint's state (formats/checkpoint.md, "What Trainer
# stores"), checked as strictly as a model file: every entry there, of the type, dtype and shape the
# build's own model gives it, finite, in range and consistent with the stored settings and with itself,
# before any of it is loaded.
#
# A checkpoint is a function of the build (its samples, settings and seed) and of its steps, so most of
# it is known before it is read: the fixed buffers and the neighbour slack are the fresh model's, bit
# for bit; the rows of ``theta`` no optimiser group has moved are their initial values; the weights
# have taken one Adam step a training step, the kernels at most as many; the learning rates lie on the
# schedule of ``train.learning_rate`` (from it down to a tenth of it); the loss history has a row every
# HISTORY_EVERY steps. (``train.iterations`` may change on resume, so the schedule's exact rates and
# the end of the warm-up are not known: what is checked holds whatever it was.) What is left (the
# learned rows, Adam's moments, the neighbour table's offsets) must be finite and within the bounds
# training itself never crosses (the model file's posterior checks, Adam's |m| <= 7.3 sqrt(v)).
# ``check_state`` raises InputError (exit 3) naming the entry.
ENTRIES = ("step", "n", "model", "optimizer", "table_offsets", "table_slack", "history")
MOMENTS = ("step", "exp_avg", "exp_avg_sq")
# Adam's first moment is bounded by its second: |m| <= (1 - b1) / sqrt(1 - b2) / sqrt(1 - b1^2 / b2)
# sqrt(v) (Cauchy-Schwarz over the two running sums), 7.27 sqrt(v) for b1 = 0.9, b2 = 0.999; with a
# margin for float32 rounding, and an absolute floor where v underflowed.
MOMENT_RATIO = 8.0
MOMENT_FLOOR = 1e-18


class _Refusal(Exception):
    """An entry that is not what this build's checkpoint holds (``belongs``: a mismatch with the
    build rather than a malformed value)."""

    def __init__(self, entry: str, why: str, belongs: bool = False) -> None:
        super().__init__(entry, why)
        self.entry, self.why, self.belongs = entry, why, belongs


def check_state(trainer: Trainer, state: Any) -> None:
    """Refuse (InputError naming ``trainer.checkpoint`` and the entry) a state the trainer must not
    resume from."""
    try:
        _check(trainer, state)
    except _Refusal as refusal:
        if refusal.belongs:
            raise InputError(trainer.checkpoint, f"does not belong to this build ({refusal.entry}: {refusal.why}); "
                                                 "start over with --force") from None
        raise InputError(trainer.checkpoint, f"corrupt checkpoint: {refusal.entry} {refusal.why}; start over with "
                                             "--force") from None


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _tensor(value: Any, entry: str, like: torch.Tensor) -> torch.Tensor:
    """``value`` as a tensor of exactly ``like``'s dtype and shape, all finite."""
    if not isinstance(value, torch.Tensor):
        raise _Refusal(entry, f"must be a tensor, not {type(value).__name__}")
    if value.dtype != like.dtype:
        raise _Refusal(entry, f"is {value.dtype}, not {like.dtype}")
    if tuple(value.shape) != tuple(like.shape):
        raise _Refusal(entry, f"has shape {tuple(value.shape)}, this build's is {tuple(like.shape)}", belongs=True)
    if value.dtype.is_floating_point and not bool(torch.isfinite(value).all()):
        raise _Refusal(entry, "holds non-finite values")
    return value


def _keys(value: Any, entry: str, expected: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _Refusal(entry, f"must be a mapping, not {type(value).__name__}")
    missing = [k for k in expected if k not in value]
    if missing:
        raise _Refusal(entry or "the state", f"lacks {', '.join(missing)}", belongs=True)
    extra = [k for k in value if k not in expected]
    if extra:
        raise _Refusal(f"{entry}.{extra[0]}" if entry else str(extra[0]), "is not an entry of a checkpoint")
    return value


def _check(trainer: Trainer, state: Any) -> None:
    _keys(state, "", ENTRIES)
    n, step = state["n"], state["step"]
    if not _is_int(n) or n != trainer.n:
        raise _Refusal("n", f"it was trained on {n!r} points, these are {trainer.n}", belongs=True)
    if not _is_int(step) or not 0 <= step <= trainer.iterations:
        raise _Refusal("step", f"must be an integer in [0, {trainer.iterations}] (train.iterations), not "
                               f"{_brief(step)}", belongs=_is_int(step))
    # history: a row every HISTORY_EVERY steps, [step, elbo, nll, kl] with elbo = -(nll + kl)
    history = state["history"]
    if not (isinstance(history, np.ndarray) and history.dtype == np.float64 and history.ndim == 2
            and history.shape[1] == 4):
        raise _Refusal("history", "must be a (T, 4) float64 array")
    if not np.all(np.isfinite(history)) or not np.array_equal(history[:, 1], -(history[:, 2] + history[:, 3])):
        raise _Refusal("history", "holds non-finite or inconsistent values (elbo = -(nll + kl))")
    # a row at every multiple of HISTORY_EVERY up to the step, and at the last step of each earlier run
    steps = history[:, 0]
    every = np.arange(HISTORY_EVERY, step + 1, HISTORY_EVERY, dtype=np.float64)
    if (steps.size and (not np.all(steps == np.floor(steps)) or steps[0] < 1 or steps[-1] > step
                        or not np.all(np.diff(steps) > 0))) or not np.isin(every, steps).all():
        raise _Refusal("history", f"holds the steps of another run (rows at {_brief(steps.tolist())}, step {step})",
                       belongs=True)
    kernel_steps = _check_optimizer(trainer, state["optimizer"], step)
    _check_model(trainer, _keys(state["model"], "model", tuple(trainer.model.state_dict())), kernel_steps)
    _check_table(trainer, state["table_offsets"], state["table_slack"])


def _brief(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 24 else f"{value:.4g}" if isinstance(value, (int, float)) else text[:21] + "..."


def _check_model(trainer: Trainer, model: dict[str, Any], steps: dict[str, int]) -> None:
    """``steps``: the Adam steps each optimiser group has taken (``_check_optimizer``)."""
    fresh = trainer.model.state_dict()
    for name, like in fresh.items():
        value = _tensor(model[name], f"model.{name}", like)
        if name != "theta" and not torch.equal(value, like):
            raise _Refusal(f"model.{name}", "differs from this build's (a fixed buffer: from the samples and the "
                                            "settings)", belongs=True)
    theta = model["theta"]
    for group in trainer.optimizer.param_groups:  # rows of a group that never stepped: still the initial values
        if not steps[group["name"]] and not torch.equal(theta[group["rows"]], fresh["theta"][group["rows"]]):
            raise _Refusal("model.theta", f"rows of {group['name']} changed though they were never trained",
                           belongs=True)
    frozen = torch.ones(theta.shape[0], dtype=torch.bool)
    for rows in trainer.model.trainable_rows().values():
        frozen[rows] = False
    if not torch.equal(theta[frozen], fresh["theta"][frozen]):
        raise _Refusal("model.theta", "rows of frozen parameters differ from their initial values", belongs=True)
    probe = copy.deepcopy(trainer.model)  # the posterior of these values, not of the trainer's
    with torch.no_grad():
        probe.theta.copy_(theta)
    position_std = math.sqrt(float(probe.prior_position_var.max())) if probe.hinges else 0.0
    try:
        check_posterior(posterior_arrays(probe), position_std, probe.radius)
    except ValueError as exc:
        raise _Refusal("model.theta", f"is not a posterior training can reach: {exc}") from None


def _check_optimizer(trainer: Trainer, optimizer: Any, step: int) -> dict[str, int]:
    """The optimiser's entries; returns the Adam steps each group has taken."""
    optimizer = _keys(optimizer, "optimizer", ("state", "param_groups"))
    groups, mine = optimizer["param_groups"], trainer.optimizer.param_groups
    if not isinstance(groups, list) or len(groups) != len(mine):
        raise _Refusal("optimizer.param_groups", f"must list this build's {len(mine)} groups", belongs=True)
    base = trainer.settings.learning_rate
    rates: dict[str, float] = {}
    for i, (stored, group) in enumerate(zip(groups, mine)):
        entry = f"optimizer.param_groups[{i}]"
        stored = _keys(stored, entry, ("lr", "name", "rows"))
        if stored["name"] != group["name"] or stored["rows"] != [group["rows"].start, group["rows"].stop]:
            raise _Refusal(entry, f"is not this build's {group['name']} group", belongs=True)
        lr = stored["lr"]
        # the rate the last step ran with: the base rate before any step, then on the schedule (from the
        # base down to a tenth of it); the kernels' is the weights', or 0 in the warm-up
        if step == 0:
            allowed, wanted = lr == base, f"{base!r}, train.learning_rate, at step 0"
        elif group["name"] == "kernels":
            allowed, wanted = lr == 0.0 or lr == rates.get("weights"), "0 (the warm-up) or the weights' rate"
        else:
            allowed = isinstance(lr, float) and base / 10 * (1 - 1e-12) <= lr <= base
            wanted = f"in [{base / 10:g}, {base:g}], train.learning_rate's schedule"
        if not (isinstance(lr, float) and math.isfinite(lr) and allowed):
            raise _Refusal(f"{entry}.lr", f"must be {wanted}, not {_brief(lr)}",
                           belongs=isinstance(lr, float) and math.isfinite(lr) and 0 <= lr <= 1)
        rates[group["name"]] = lr
    state = optimizer["state"]
    if not isinstance(state, dict) or not all(_is_int(k) for k in state):
        raise _Refusal("optimizer.state", "must map group indices to moments")
    extra = [k for k in state if not 0 <= k < len(mine)]
    if extra:
        raise _Refusal(f"optimizer.state.{extra[0]}", "is not a group of this build", belongs=True)
    steps: dict[str, int] = {}
    for i, group in enumerate(mine):
        entry = f"optimizer.state.{i}"
        name = group["name"]
        # the weights step at every training step; the kernels at most as often, and in the last
        # step when its rate is not 0 (Adam skips a group whose rate is 0)
        needed = name == "weights" and step > 0 or name == "kernels" and step > 0 and rates[name] > 0
        if i not in state:
            if needed:
                raise _Refusal(entry, f"lacks the moments of group {name}, which stepped by step {step}", belongs=True)
            steps[name] = 0
            continue
        moments = _keys(state[i], entry, MOMENTS)
        counter = float(_tensor(moments["step"], f"{entry}.step", torch.zeros((), dtype=torch.float32)))
        if not (counter.is_integer() and (counter == step if name == "weights" else 1 <= counter <= step)):
            wanted = f"the {step} steps" if name == "weights" else f"1 to {step} steps"
            raise _Refusal(f"{entry}.step", f"is {counter:g}, not {wanted} group {name} can have taken by step {step}",
                           belongs=True)
        steps[name] = int(counter)
        block = trainer.optimizer.block(i)
        m = _tensor(moments["exp_avg"], f"{entry}.exp_avg", block)
        v = _tensor(moments["exp_avg_sq"], f"{entry}.exp_avg_sq", block)
        if bool((v < 0).any()):
            raise _Refusal(f"{entry}.exp_avg_sq", "holds negative values (a mean of squares)")
        if bool((m.abs() > MOMENT_RATIO * v.sqrt() + MOMENT_FLOOR).any()):
            raise _Refusal(f"{entry}.exp_avg", f"exceeds {MOMENT_RATIO:g} sqrt(exp_avg_sq), which Adam's moments "
                                               "never do")
    return steps


def _check_table(trainer: Trainer, offsets: Any, slack: Any) -> None:
    model = trainer.model
    offsets = _tensor(offsets, "table_offsets", trainer.table_offsets)
    slack = _tensor(slack, "table_slack", trainer.table_slack)
    if not torch.equal(slack, trainer.table_slack):
        raise _Refusal("table_slack", "differs from this build's (from the hinges' radii)", belongs=True)
    if not model.learn_positions:
        if bool((offsets != 0).any()):
            raise _Refusal("table_offsets", "must be 0: this build does not learn positions", belongs=True)
        return
    # where the neighbour lists were built: hinge positions, so as far from their priors as a hinge may go
    drift = float((offsets * model.hinge_spacing).abs().max()) if model.hinges else 0.0
    allowed = MAX_DRIFT * (math.sqrt(float(model.prior_position_var.max())) + model.radius) if model.hinges else 0.0
    if drift > allowed:
        raise _Refusal("table_offsets", f"put hinges {drift:.3g} m from where they started (more than "
                                        f"{allowed:.3g} m)")
