"""The path samplers' steps and the SDE's diffusion coefficients, written out from the paper-level formulas.

Nothing here calls :mod:`gf.sampling`: these are the answers the implementation is checked against
(tests/test_path_formulas.py, and the exact moments of tests/test_stochastic.py). A step goes from ``t`` to ``s > t``
(``h = s - t``) on a Gaussian path ``x_t = alpha_t x1 + sigma_t eps`` with the predictions ``x1`` and ``eps`` at
``(t, x)``; ``z`` is the standard normal draw the step injects, scaled by the temperature ``T``. The coefficients
``c = (alpha, sigma, d_alpha, d_sigma)`` are plain floats.
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Coeffs(NamedTuple):
    alpha: float
    sigma: float
    d_alpha: float
    d_sigma: float


def fm_ot(t: float) -> Coeffs:
    """FM-OT: ``alpha_t = t``, ``sigma_t = 1 - t``."""
    return Coeffs(t, 1.0 - t, 1.0, -1.0)


def fm_cs(t: float) -> Coeffs:
    """FM-CS: ``alpha_t = sin(pi t / 2)``, ``sigma_t = cos(pi t / 2)``."""
    a = math.pi * t / 2
    return Coeffs(math.sin(a), math.cos(a) if t < 1 else 0.0, math.pi / 2 * math.cos(a), -math.pi / 2 * math.sin(a))


PATHS = {"ot": fm_ot, "cs": fm_cs}


def diffusion(name: str, norm: float, c: Coeffs) -> float:
    """``w(t)``: ``sigma`` = norm sigma_t; ``sbdm`` = norm (sigma^2 d_alpha / alpha - sigma d_sigma), 0 where
    ``alpha_t = 0``; ``constant`` = norm."""
    if name == "sigma":
        return norm * c.sigma
    if name == "sbdm":
        if c.alpha == 0:
            return 0.0
        return norm * (c.sigma**2 * c.d_alpha / c.alpha - c.sigma * c.d_sigma)
    if name == "constant":
        return norm
    raise KeyError(name)


def ancestral(x, x1, ct: Coeffs, cs: Coeffs, temperature: float, z, last: bool):
    """A draw of ``q(x_s | x_t, x1)``: the forward ``x_t | x_s ~ N(a x_s, v)``, ``a = alpha_t / alpha_s``,
    ``v = sigma_t^2 - a^2 sigma_s^2``; posterior mean ``a sigma_s^2 / sigma_t^2 x + alpha_s v / sigma_t^2 x1`` and
    std ``sqrt(v sigma_s^2 / sigma_t^2)``; ``mean + T std z``, and the mean alone on the last step."""
    a = ct.alpha / cs.alpha
    v = ct.sigma**2 - a**2 * cs.sigma**2
    mean = a * cs.sigma**2 / ct.sigma**2 * x + cs.alpha * v / ct.sigma**2 * x1
    if last:
        return mean
    std = math.sqrt(max(v * cs.sigma**2 / ct.sigma**2, 0.0))
    return mean + temperature * std * z


def ddim(x1, eps, cs: Coeffs):
    """``x_s = alpha_s x1 + sigma_s eps``."""
    return cs.alpha * x1 + cs.sigma * eps


def sde(x, x1, eps, ct: Coeffs, h: float, temperature: float, name: str, norm: float, z, last: bool,
        last_step: str = "mean"):
    """Euler-Maruyama on ``dx = [u + w score] dt + T sqrt(2 w) dW`` with ``u = d_alpha_t x1 + d_sigma_t eps`` and
    ``score = -eps / sigma_t``, everything at ``t``: ``x + h (u - w eps / sigma_t) + T sqrt(2 w h) z``. The last
    step: ``mean`` (without the noise), ``euler`` (``x + h u``) or ``tweedie`` (``x1``)."""
    u = ct.d_alpha * x1 + ct.d_sigma * eps
    if last and last_step == "tweedie":
        return x1
    if last and last_step == "euler":
        return x + h * u
    w = diffusion(name, norm, ct)
    mean = x + h * (u - w / ct.sigma * eps)
    if last:
        return mean
    return mean + temperature * math.sqrt(2 * w * h) * z
