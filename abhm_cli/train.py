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
from typing import Any, NamedTuple, NoReturn

import numpy as np
import torch

from abhm_cli import interrupts
from abhm_cli.config import TrainSettings
from abhm_cli.errors import AbhmError, InputError, TrainingInterrupted
from abhm_cli.formats.checkpoint import load_checkpoint, save_checkpoint
from abhm_cli.formats.model_npz import MAX_DRIFT, MAX_LOG_GAMMA
from abhm_cli.model.abhm import ABHM, PARAMETER_NAMES, POSITION_NOISE_CAP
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
        """Restore the state; a checkpoint that is not one of this model's is bad input (exit 3)."""
        state = load_checkpoint(self.checkpoint, max_bytes=self._checkpoint_budget())

        def bad(why: str) -> InputError:
            return InputError(self.checkpoint, f"does not belong to this build ({why}); start over with --force")

        needed = {"step", "model", "optimizer", "table_offsets", "history", "n"}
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
        offsets = state["table_offsets"]
        if not (isinstance(offsets, torch.Tensor) and offsets.shape == self.table_offsets.shape
                and offsets.dtype == self.table_offsets.dtype):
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
        for moments in self.optimizer.state.values():
            for key, value in moments.items():
                if not bool(torch.isfinite(value).all()):
                    raise bad(f"non-finite optimiser state {key!r}")
        if not all(bool(torch.isfinite(t).all()) for t in self.model.state_dict().values()) \
                or not np.all(np.isfinite(history)) or not bool(torch.isfinite(offsets).all()) \
                or not bool(torch.isfinite(slack).all()):
            raise bad("non-finite values")
        self.step = step
        self.history = [dict(zip(("step", "elbo", "nll", "kl"), map(float, row))) for row in history]
        self.table_offsets = offsets
        self.table_slack = slack
        self._set_limits()
        self.table = self._build_lists(self.table_offsets)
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
