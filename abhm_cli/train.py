"""Stochastic variational inference for the ABHM, with checkpoints and exact resume.

Every random draw is a function of (seed, step) only: the minibatch order of epoch e comes from a
generator seeded with (seed, e), the reparameterisation noise of step s from (seed, s). A checkpoint
therefore needs only the parameters, the optimiser state, the step and the neighbour table's hinge
positions, and a resumed run ends with the same posterior as an uninterrupted one.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abhm_cli.atomic import atomic_path
from abhm_cli.config import TrainSettings
from abhm_cli.model.abhm import ABHM, POSITION_NOISE_CAP
from abhm_cli.model.neighbours import HingeIndex
from abhm_cli.progress import Progress
from abhm_cli.scan import Samples

HISTORY_EVERY = 10
SLACK_FRACTION = 0.25  # of a hinge's radius: how far a drawn position may be from the neighbour lists' one
_EPOCH_STREAM = 0x5EED0001
_NOISE_STREAM = 0x5EED0002


class TrainingInterrupted(Exception):
    """Ctrl-C during training: a checkpoint was written at ``step``."""

    def __init__(self, step: int, checkpoint: Path) -> None:
        super().__init__(f"interrupted at step {step}; checkpoint {checkpoint}")
        self.step = step
        self.checkpoint = checkpoint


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
    weights = [p for n, p in model.named_parameters() if n.startswith(("weight_", "bias_", "noise_")) and p.requires_grad]
    groups: list[dict[str, Any]] = [{"params": weights, "lr": lr, "name": "weights"}]
    if kernel:
        groups.append({"params": kernel, "lr": lr, "name": "kernels"})
    return groups


def learning_rate(settings: TrainSettings, step: int) -> float:
    """Exponential decay from the base rate to a tenth of it over the run."""
    return settings.learning_rate * 0.1 ** (step / max(settings.iterations, 1))


class Trainer:
    def __init__(self, model: ABHM, samples: Samples, settings: TrainSettings, checkpoint: Path) -> None:
        if len(samples) == 0:
            raise ValueError("no training points")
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
        self.free_start = torch.as_tensor(free.start, dtype=torch.float32)
        self.free_ends = torch.cumsum(torch.as_tensor(free.count, dtype=torch.int64), 0)
        self.explicit = int(self.xy.shape[0])
        self.n = len(samples)
        self.batch = min(settings.batch_size, self.n)
        self.steps_per_epoch = math.ceil(self.n / self.batch)
        self.optimizer = torch.optim.Adam(_param_groups(model, settings.learning_rate), lr=settings.learning_rate)
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.table_positions = model.position_mean.detach().clone()
        self.table_slack = self._slack()
        self.table = HingeIndex(self.table_positions, model.hinge_radius + self.table_slack)
        self.rebuilds = 0
        self._epoch = -1
        self._perm = torch.zeros(0, dtype=torch.int64)

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self) -> None:
        state = {
            "step": self.step,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "table_positions": self.table_positions,
            "table_slack": self.table_slack,
            "history": self.history,
            "n": self.n,
        }
        with atomic_path(self.checkpoint) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self) -> None:
        state = torch.load(self.checkpoint, weights_only=False)
        if state["n"] != self.n:
            raise ValueError(f"checkpoint was trained on {state['n']} points, these are {self.n}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.history = list(state["history"])
        self.table_positions = state["table_positions"]
        self.table_slack = state["table_slack"]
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
        d = self.free_start[segment] + torch.rand(segment.shape[0], generator=generator) * self.free_length[segment]
        xy[~explicit] = self.scan_origin[self.free_scan[segment]] + d[:, None] * self.free_direction[segment]
        return xy, y

    def _set_learning_rates(self, step: int) -> None:
        warm = step < int(self.settings.warmup_fraction * self.settings.iterations)
        lr = learning_rate(self.settings, step)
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

    def run_step(self) -> dict[str, float]:
        step = self.step
        idx = self._batch_indices(step)
        noise = _generator(_NOISE_STREAM, self.settings.seed, step)
        table, _ = self.model.hinge_table(noise)
        xy, y = self._points(idx, noise)
        mean, var = self.model.logit_moments(xy, self._neighbours().pairs(xy), table=table)
        logits = mean + var.sqrt() * torch.randn(mean.shape, generator=noise)
        occupied, free = self.model.log_likelihoods(logits)
        nll = -(y * occupied + (1 - y) * free).mean()
        kl = self.model.kl() / self.n
        loss = nll + kl
        self._set_learning_rates(step)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.step = step + 1
        return {"step": float(self.step), "elbo": -loss.item(), "nll": nll.item(), "kl": kl.item()}

    def train(self, progress: Progress | None = None, resume: bool = False) -> TrainResult:
        resumed_from = None
        if resume and self.checkpoint.exists():
            self.load_checkpoint()
            resumed_from = self.step
        if self.settings.threads:
            torch.set_num_threads(self.settings.threads)
        start = time.monotonic()
        if progress:
            progress.begin(self.step)
        # Ctrl-C only raises a flag: the step in flight completes, so the checkpoint is consistent.
        interrupted = threading.Event()
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, lambda *_: interrupted.set())
        try:
            while self.step < self.settings.iterations and not interrupted.is_set():
                record = self.run_step()
                if self.step % HISTORY_EVERY == 0 or self.step == self.settings.iterations:
                    self.history.append(record)
                if progress:
                    progress.update(self.step, record["elbo"], self.batch)
                if self.step % self.settings.checkpoint_every == 0:
                    self.save_checkpoint()
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        if interrupted.is_set():
            self.save_checkpoint()
            if progress:
                progress.close()
            raise TrainingInterrupted(self.step, self.checkpoint)
        self.save_checkpoint()
        if progress:
            progress.close()
        return TrainResult(self.step, time.monotonic() - start, self.history, resumed_from)


def history_array(history: list[dict[str, float]]) -> np.ndarray:
    return np.array([[h["step"], h["elbo"], h["nll"], h["kl"]] for h in history], dtype=np.float64).reshape(-1, 4)
