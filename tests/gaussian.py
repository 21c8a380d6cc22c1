"""Closed-form marginal fields of Gaussian data N(mu, Sigma) under a Gaussian path (for exactness tests).

With x_t = a x1 + s x0, x1 ~ N(mu, Sigma), x0 ~ N(0, I): x_t ~ N(a mu, C), C = a^2 Sigma + s^2 I, and
E[x1 | x_t] = mu + a Sigma C^-1 (x - a mu), E[x0 | x_t] = s C^-1 (x - a mu), so the marginal velocity is
u_t(x) = d_a mu + (d_a a Sigma + d_s s I) C^-1 (x - a mu) and the optimal noise prediction E[x0 | x_t].
"""

import torch
from torch import nn

from gf.paths import VPScheduler


class GaussianOracle(nn.Module):
    """``net(t, x, cond, null_mask)`` returning the exact marginal velocity (or noise) of N(mu, Sigma)."""

    def __init__(self, scheduler, mu, sigma, predict="velocity"):
        super().__init__()
        self.scheduler, self.predict = scheduler, predict
        self.register_buffer("mu", mu)
        self.register_buffer("cov", sigma)
        self.dummy = nn.Parameter(torch.zeros((), dtype=mu.dtype))  # gives the module a device/dtype
        self.calls = 0

    def forward(self, t, x, cond=None, null_mask=None):
        self.calls += 1
        t = torch.as_tensor(t, dtype=x.dtype).reshape(-1)[:1].squeeze()  # one time per call in these tests
        c = self.scheduler(t)
        d = x.shape[1]
        eye = torch.eye(d, dtype=x.dtype)
        C = c.alpha_t**2 * self.cov + c.sigma_t**2 * eye
        r = torch.linalg.solve(C, (x - c.alpha_t * self.mu).T).T
        if self.predict == "epsilon":
            return c.sigma_t * r
        if self.predict == "x1":  # E[x1 | x]
            return self.mu + c.alpha_t * r @ self.cov.T
        if self.predict == "v":  # v = alpha E[x0 | x] - sigma E[x1 | x]
            return c.alpha_t * c.sigma_t * r - c.sigma_t * (self.mu + c.alpha_t * r @ self.cov.T)
        # d_sigma * sigma = d(sigma^2)/2dt; for VP it is -alpha d_alpha, finite at t = 1 where d_sigma = -inf
        ds_s = -c.alpha_t * c.d_alpha_t if isinstance(self.scheduler, VPScheduler) else c.d_sigma_t * c.sigma_t
        A = c.d_alpha_t * c.alpha_t * self.cov + ds_s * eye
        return c.d_alpha_t * self.mu + r @ A.T


def reference_gaussian(d=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(d, generator=g, dtype=torch.float64)
    L = torch.randn(d, d, generator=g, dtype=torch.float64) * 0.5
    sigma = L @ L.T + 0.3 * torch.eye(d, dtype=torch.float64)
    return mu, sigma


def start_noise(scheduler, mu, sigma, n, seed=1):
    """Exact samples of p_0 = N(a_0 mu, a_0^2 Sigma + s_0^2 I) (N(0, I) for OT/cosine; VP's a_0 is only near 0)."""
    g = torch.Generator().manual_seed(seed)
    c = scheduler(torch.tensor(0.0, dtype=torch.float64))
    x1 = mu + torch.randn(n, mu.numel(), generator=g, dtype=torch.float64) @ torch.linalg.cholesky(sigma).T
    return c.alpha_t * x1 + c.sigma_t * torch.randn(n, mu.numel(), generator=g, dtype=torch.float64)


def assert_matches_gaussian(x, mu, sigma, n_sigma=5.0, cov_tol=0.06):
    n = x.shape[0]
    se = torch.sqrt(torch.diag(sigma) / n)
    assert torch.all((x.mean(0) - mu).abs() < n_sigma * se), (x.mean(0), mu)
    cov = torch.cov(x.T)
    assert torch.linalg.norm(cov - sigma) / torch.linalg.norm(sigma) < cov_tol, (cov, sigma)
