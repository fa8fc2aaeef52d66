"""The filter's motion stage: odometry increments applied to the particles, with noise.

[P] pure: randomness from the caller's ``numpy.random.Generator``, no clock.

Two models (``docs/filter.md``):

* AMCL's differential-drive odometry model (``alpha``: variances proportional to the
  squared motion), reverse motion taking the noise of the equivalent forward motion, plus a
  minimum roughening on x, y and theta;
* the paper's: exact odometry then a uniform +-``jitter_m`` on x and y.

Buffers are allocated in ``__init__``; :meth:`MotionModel.apply` writes into the state it
is given (``(>= 3, N)`` float32 rows x, y, theta).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

F32 = np.float32
TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
WRAP_EVERY = 64  # predicts between two heading wraps (float32 keeps 1e-5 rad at 400 rad)


class MotionModel:
    """Moves ``n`` particles by odometry increments (metres, radians) with noise.

    Args:
        n: particles.
        rng: draws the noise tables at construction (``noise="table"``); the same
            generator must be passed to :meth:`apply`.
        alpha: AMCL noise coefficients (a1 rot<-rot, a2 rot<-trans, a3 trans<-trans,
            a4 trans<-rot).
        roughen_m, roughen_rad: minimum 1-sigma noise per predict.
        jitter_m: the paper's uniform jitter (replaces the AMCL model when set).
        noise: ``"table"`` (random windows of standard-normal tables) or ``"fresh"``.
    """

    def __init__(
        self,
        n: int,
        rng: np.random.Generator,
        *,
        alpha: tuple[float, float, float, float],
        roughen_m: float,
        roughen_rad: float,
        jitter_m: float | None,
        noise: Literal["table", "fresh"],
    ) -> None:
        self.n = n
        self.alpha = alpha
        self.roughen_m = roughen_m
        self.roughen_rad = roughen_rad
        self.jitter_m = jitter_m
        self.noise_mode = noise
        self._tmp = np.empty(n, F32)
        self._t = np.empty(n, F32)
        self._tmp2 = np.empty((2, n), F32)
        self._cs = np.empty((2, n), F32)
        self._predicts_since_wrap = 0
        if noise == "table":
            size = max(1 << 15, 4 * n)
            self._noise_table = rng.standard_normal((3, size), dtype=F32)
            self._rough_table = rng.standard_normal((2, size), dtype=F32)
            self._rough_table *= F32(roughen_m)
            self._noise_span = size - n + 1
        elif noise == "fresh":
            self._noise_buf = np.empty((3, n), F32)
            self._rough_buf = np.empty((2, n), F32)
        else:
            raise ValueError(f"unknown noise mode {noise!r}")
        self._uniform2 = np.empty((2, n), F32)

    def _noise(self, rng: np.random.Generator) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Three rows of N(0, 1) and two rows of N(0, roughen_m^2), for one predict."""
        n = self.n
        if self.noise_mode == "table":
            r = int(rng.bit_generator.random_raw())  # one 64-bit draw, two offsets
            span = self._noise_span
            a, b = r % span, (r >> 32) % span
            return self._noise_table[:, a : a + n], self._rough_table[:, b : b + n]
        rng.standard_normal(out=self._noise_buf, dtype=F32)
        rng.standard_normal(out=self._rough_buf, dtype=F32)
        self._rough_buf *= F32(self.roughen_m)
        return self._noise_buf, self._rough_buf

    def apply(
        self,
        state: NDArray[np.float32],
        dx_m: float,
        dy_m: float,
        dtheta_rad: float,
        rng: np.random.Generator,
    ) -> None:
        """Move the particles of ``state`` (rows x, y, theta) by an increment in the robot
        frame of the previous pose, with noise. Positions are not clamped. No allocation."""
        xy, th = state[:2], state[2]
        moved = dx_m != 0.0 or dy_m != 0.0 or dtheta_rad != 0.0
        if self.jitter_m is not None:
            if moved:
                cs, tmp = self._cs, self._tmp
                np.cos(th, out=cs[0])
                np.sin(th, out=cs[1])
                # x += dx cos - dy sin ; y += dx sin + dy cos
                np.multiply(cs, float(dx_m), out=self._tmp2)
                xy += self._tmp2
                np.multiply(cs[1], float(dy_m), out=tmp)
                xy[0] -= tmp
                np.multiply(cs[0], float(dy_m), out=tmp)
                xy[1] += tmp
                th += float(dtheta_rad)
            u = self._uniform2
            rng.random(out=u, dtype=F32)
            u -= 0.5
            u *= float(2.0 * self.jitter_m)
            xy += u
        else:
            a1, a2, a3, a4 = self.alpha
            trans = math.hypot(dx_m, dy_m)
            rot1 = math.atan2(dy_m, dx_m) if trans > 1e-4 else 0.0
            rot2 = wrap_scalar(dtheta_rad - rot1)
            # a reversing robot: take the noise of the equivalent forward motion (AMCL):
            # the distance of each rotation from 0 or from pi, whichever is nearer
            r1n = abs(rot1) if abs(rot1) <= HALF_PI else math.pi - abs(rot1)
            r2n = abs(rot2) if abs(rot2) <= HALF_PI else math.pi - abs(rot2)
            sd_r1 = math.sqrt(a1 * r1n * r1n + a2 * trans * trans)
            sd_t = math.sqrt(a3 * trans * trans + a4 * (r1n * r1n + r2n * r2n))
            # the second rotation's noise and the heading roughening share one draw
            sd_r2 = math.sqrt(a1 * r2n * r2n + a2 * trans * trans + self.roughen_rad**2)
            noise, rough = self._noise(rng)
            if moved:
                ang, t, cs = self._tmp, self._t, self._cs
                np.multiply(noise[0], float(-sd_r1), out=ang)
                np.add(ang, th, out=ang)
                ang += float(rot1)  # heading of the translation, with its noise
                np.cos(ang, out=cs[0])
                np.sin(ang, out=cs[1])
                np.multiply(noise[1], float(-sd_t), out=t)
                t += float(trans)
                np.multiply(cs, t, out=cs)
                xy += cs
                np.multiply(noise[2], float(-sd_r2), out=th)
                th += ang
                th += float(rot2)
            elif sd_r2 > 0:
                np.multiply(noise[2], float(sd_r2), out=self._tmp)
                th += self._tmp
            if self.roughen_m > 0:
                xy += rough
        self._predicts_since_wrap += 1
        if self._predicts_since_wrap >= WRAP_EVERY:
            wrap_inplace(th, self._tmp)
            self._predicts_since_wrap = 0


def wrap_scalar(a: float) -> float:
    """An angle (rad) wrapped into [-pi, pi)."""
    return (a + math.pi) % TWO_PI - math.pi


def wrap_inplace(a: NDArray[np.float32], tmp: NDArray[np.float32]) -> None:
    """Wrap angles into [-pi, pi] in place: a -= 2 pi * rint(a / 2 pi) (``np.remainder`` on
    float32 is ~20x slower). ``tmp`` is scratch of ``a``'s shape."""
    np.multiply(a, float(1.0 / TWO_PI), out=tmp)
    np.rint(tmp, out=tmp)
    np.multiply(tmp, float(TWO_PI), out=tmp)
    np.subtract(a, tmp, out=a)
