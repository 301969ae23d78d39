"""Delay and loss models of one direction of the channel.

One :class:`DelayModel` answers, for each sample in send order, how long that sample
waits or that it is lost. The same objects drive the lockstep :class:`~channel.link.Link`
and the real-time relay, so a seed gives the same delays in both.

Randomness comes from three independent streams spawned from ``(seed, direction)``: the
unknown delay draw, the per-sample jitter and the per-sample loss. Jitter and loss are
drawn for every sample, lost or not, so switching loss on does not change which jitter
the surviving samples get.
"""

from __future__ import annotations

import zlib

import numpy as np

from common.config import LinkConfig, LossConfig
from common.errors import ConfigError

# Uniforms drawn per refill: the hot path then only indexes a preallocated array.
_BLOCK = 1024


class DelayModel:
    """Per-sample delay (ns) or loss of one channel direction, in send order.

    Build it with :func:`make_delay_model`. ``nominal_delay_s`` is the base delay (the
    configured one, or the one drawn for ``unknown``); ``drawn_delay_s`` is the drawn
    value for ``unknown`` and ``None`` otherwise; ``reorder`` tells a link whether it may
    release samples out of send order.
    """

    __slots__ = (
        "kind",
        "nominal_delay_s",
        "drawn_delay_s",
        "jitter_s",
        "reorder",
        "loss_model",
        "loss_probability",
        "mean_burst",
        "period_s",
        "_base_ns",
        "_jitter_ns",
        "_jit_rng",
        "_jit_buf",
        "_jit_i",
        "_loss_rng",
        "_loss_buf",
        "_loss_i",
        "_p_enter_burst",
        "_p_leave_burst",
        "_in_burst",
    )

    def __init__(
        self,
        kind: str,
        nominal_delay_s: float,
        jitter_s: float,
        reorder: bool,
        loss: LossConfig,
        period_s: float,
        jitter_rng: np.random.Generator,
        loss_rng: np.random.Generator,
        drawn_delay_s: float | None = None,
    ) -> None:
        self.kind = kind
        self.nominal_delay_s = float(nominal_delay_s)
        self.drawn_delay_s = drawn_delay_s
        self.jitter_s = float(jitter_s)
        self.reorder = bool(reorder)
        self.loss_model = loss.model
        self.loss_probability = float(loss.probability)
        self.mean_burst = float(loss.mean_burst)
        self.period_s = float(period_s)
        self._base_ns = round(self.nominal_delay_s * 1e9)
        self._jitter_ns = self.jitter_s * 1e9
        self._jit_rng = jitter_rng
        self._jit_buf = np.empty(_BLOCK)
        self._jit_i = _BLOCK
        self._loss_rng = loss_rng
        self._loss_buf = np.empty(_BLOCK)
        self._loss_i = _BLOCK
        # Gilbert-Elliott with a lossless good state and an all-lost bad state: bursts
        # are geometric with mean 1/p_leave, the long-run loss rate is
        # p_enter / (p_enter + p_leave) = probability.
        self._p_leave_burst = 0.0
        self._p_enter_burst = 0.0
        self._in_burst = False
        if self.loss_model == "bursty" and 0.0 < self.loss_probability < 1.0:
            p = self.loss_probability
            self._p_leave_burst = 1.0 / self.mean_burst
            self._p_enter_burst = p * self._p_leave_burst / (1.0 - p)
            # Start in the stationary distribution so that the rate has no start-up bias.
            self._in_burst = self._next_loss_u() < p

    @property
    def max_delay_s(self) -> float:
        """Longest delay any sample can get (base plus full jitter)."""
        return self.nominal_delay_s + self.jitter_s

    @property
    def nominal_delay_samples(self) -> float:
        """Base delay in loop periods (the paper's N for a constant delay)."""
        return self.nominal_delay_s / self.period_s

    def next_delay_ns(self) -> int | None:
        """Delay of the next sample in send order (ns), or ``None`` if it is lost."""
        delay_ns = self._base_ns
        if self._jitter_ns > 0.0:
            i = self._jit_i
            if i == _BLOCK:
                self._jit_rng.random(out=self._jit_buf)
                i = 0
            delay_ns += round(float(self._jit_buf[i]) * self._jitter_ns)
            self._jit_i = i + 1
        if self.loss_model != "none" and self._is_lost():
            return None
        return delay_ns

    def _is_lost(self) -> bool:
        p = self.loss_probability
        if p <= 0.0:
            return False
        if p >= 1.0:
            return True
        u = self._next_loss_u()
        if self.loss_model == "random":
            return u < p
        lost = self._in_burst
        if lost:
            self._in_burst = u >= self._p_leave_burst
        else:
            self._in_burst = u < self._p_enter_burst
        return lost

    def _next_loss_u(self) -> float:
        i = self._loss_i
        if i == _BLOCK:
            self._loss_rng.random(out=self._loss_buf)
            i = 0
        self._loss_i = i + 1
        return float(self._loss_buf[i])


def make_delay_model(cfg: LinkConfig, period_s: float, seed: int, direction: str) -> DelayModel:
    """Build the delay model of one direction (e.g. ``"m2s"``) from its config.

    The streams depend only on ``seed`` and ``direction``: the same pair always gives
    the same delays, and the two directions of one channel are independent.
    """
    source = "<channel config>"
    prefix = f"channel.{direction}"
    if not direction:
        raise ConfigError(source, "channel", "direction must be a non-empty name")
    if not period_s > 0:
        raise ConfigError(source, "period_s", f"must be > 0, got {period_s!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(source, "channel.seed", f"must be an int >= 0, got {seed!r}")
    _check_loss(cfg.loss, source, f"{prefix}.loss")

    # crc32 is stable across runs and interpreters, unlike hash() on str.
    root = np.random.SeedSequence([seed, zlib.crc32(direction.encode("utf-8"))])
    draw_ss, jitter_ss, loss_ss = root.spawn(3)
    jitter_rng = np.random.default_rng(jitter_ss)
    loss_rng = np.random.default_rng(loss_ss)

    drawn: float | None = None
    jitter_s = 0.0
    if cfg.model == "constant":
        nominal_s = cfg.delay_s
    elif cfg.model == "unknown":
        lo, hi = cfg.range_s
        if not 0 <= lo <= hi:
            raise ConfigError(
                source, f"{prefix}.range_s", f"need 0 <= lo <= hi, got {cfg.range_s!r}"
            )
        drawn = float(np.random.default_rng(draw_ss).uniform(lo, hi)) if hi > lo else float(lo)
        nominal_s = drawn
    elif cfg.model == "varying":
        nominal_s = cfg.delay_s
        jitter_s = cfg.jitter_s
    else:
        raise ConfigError(source, f"{prefix}.model", f"unknown delay model {cfg.model!r}")
    if not nominal_s >= 0 or not jitter_s >= 0:
        raise ConfigError(source, f"{prefix}.delay_s", "delays must be >= 0")
    return DelayModel(
        kind=cfg.model,
        nominal_delay_s=nominal_s,
        jitter_s=jitter_s,
        reorder=cfg.reorder,
        loss=cfg.loss,
        period_s=period_s,
        jitter_rng=jitter_rng,
        loss_rng=loss_rng,
        drawn_delay_s=drawn,
    )


def _check_loss(loss: LossConfig, source: str, prefix: str) -> None:
    if loss.model not in ("none", "random", "bursty"):
        raise ConfigError(source, f"{prefix}.model", f"unknown loss model {loss.model!r}")
    p = loss.probability
    if not 0.0 <= p <= 1.0:
        raise ConfigError(source, f"{prefix}.probability", f"must lie in [0, 1], got {p!r}")
    if loss.model == "bursty" and 0.0 < p < 1.0:
        if not loss.mean_burst >= 1.0:
            raise ConfigError(
                source, f"{prefix}.mean_burst", f"must be >= 1 sample, got {loss.mean_burst!r}"
            )
        # The good->bad probability p / (mean_burst (1 - p)) must not exceed 1.
        if p / (loss.mean_burst * (1.0 - p)) > 1.0:
            raise ConfigError(
                source,
                f"{prefix}.probability",
                f"{p} is unreachable with mean_burst {loss.mean_burst}: "
                f"needs mean_burst >= p / (1 - p) = {p / (1.0 - p):.3g}",
            )
