"""Gaussian-process surrogates: an independent GP per objective (paper Algorithm 1, step 5).

Constant mean, anisotropic squared-exponential (RBF with ARD) kernel with an output scale,
hyperparameters by maximum marginal likelihood at every iteration. All objectives live in one
batched botorch ``SingleTaskGP`` (a batch dimension over the outputs, hyperparameters of their own),
fitted by ``mll.fit_ml2``: the same objective as gpytorch's exact marginal likelihood with botorch's
noise prior, with its gradient written out, one batched Cholesky factorization per L-BFGS-B step for
all outputs (several times cheaper than through autograd). The fitted model, Thompson paths and
acquisitions are botorch's; its predictions come from one factorization of its kernel matrix
(``Factor``, through the model's own modules). The optimization of each iteration starts from the previous
iteration's optimum and is bounded to ``WARM_MAXITER`` L-BFGS-B iterations and a looser stopping test
(``WARM_FTOL``; a few points more move the optimum little). It starts, per output, from whichever
has the highest likelihood on the new data (one evaluation without gradient for all): the last
optimum; the last optimum with lengthscales above ``WARM_LENGTHSCALE_MAX`` pulled back to it (with
the first handful of points a dimension often looks irrelevant and its lengthscale runs off to ~1e3
on the unit box, where the likelihood is flat in it, so a plain warm start would keep it there for
good once the data say otherwise); and gpytorch's initial values (a warm start fitted on a handful
of points can lie beyond a plateau of tiny lengthscales). Pulling back at every iteration instead
cost a dimension that is irrelevant indeed ~15 L-BFGS-B iterations per fit to run off again.
A fit from fresh hyperparameters runs to convergence. Kernel matrices up to ``MAX_CHOLESKY_SIZE``
points are factorized exactly (gpytorch switches to iterative solvers above 800 by default).

A joint fit that fails numerically (``ModelFittingError``, a kernel matrix that is not positive
definite, NaN in the likelihood, a posterior that is not finite) is redone objective by objective,
each down its own chain: retried from fresh hyperparameters, then from random ones; after that the
last good hyperparameters are used without refitting, and last a fixed prior (``FIXED_LENGTHSCALE``,
``FIXED_NOISE``); the outputs' hyperparameters then go back into one batched model. Each fallback is
noted in ``notes``; only when none of them gives a usable model does ``fit`` raise ``SurrogateError``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence

import gpytorch
import numpy as np
import torch
from botorch.exceptions.errors import ModelFittingError
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean
from linear_operator.utils.cholesky import psd_safe_cholesky
from linear_operator.utils.errors import NanError, NotPSDError

from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.tuning.mll import DTYPE, NOISE_MIN, Hyper, best_start, fit_ml2
from adaptive_mpc.tuning.threads import one_core

WARM_LENGTHSCALE_MAX = 5.0  # on the unit box: nearly flat, yet the likelihood still has a slope there
WARM_MAXITER = 25  # L-BFGS-B iterations of a warm-started fit
#: its relative-decrease stopping test: the objective is the log likelihood per point, so this stops
#: a warm fit within ~1e-4 of the optimum's total log likelihood at 1000 points
WARM_FTOL = 1e-7
MAX_CHOLESKY_SIZE = 5000  # exact factorizations up to this many points (a calibration stays below)
FIXED_LENGTHSCALE = 0.3  # the last resort: smooth on the unit box, and local enough to follow the data
FIXED_NOISE = 1e-2  # of the standardized outcome: keeps any kernel matrix of distinct points invertible
#: what a numerically failed fit or posterior raises (all else is a bug and propagates)
NUMERICAL_ERRORS = (ModelFittingError, NotPSDError, NanError, torch.linalg.LinAlgError)


class SurrogateError(AdaptiveMPCError, RuntimeError):
    """No usable GP for the data: every fit and fallback failed numerically."""


@contextlib.contextmanager
def single_threaded():
    """GP systems of up to ~1000 points gain nothing from intra-op threads, and lose several-fold
    when other processes (the evaluation workers, the other runs of a benchmark) hold the cores: run
    the optimizer's math on one core (``one_core``), torch's and the BLAS libraries' alike (scipy's
    L-BFGS-B calls OpenBLAS on vectors of a few entries; with its second thread waiting for a busy
    core each call took ~3 ms instead of microseconds, and an ask at n = 50 1.4 s instead of 0.3 s),
    with exact Cholesky factorizations (not gpytorch's iterative solvers) at every size it meets."""
    with one_core(), gpytorch.settings.max_cholesky_size(MAX_CHOLESKY_SIZE):
        yield


def _new_gp(x: torch.Tensor, y: torch.Tensor) -> SingleTaskGP:
    """One GP per column of y, batched in one model."""
    batch = torch.Size([y.shape[-1]])
    kernel = ScaleKernel(RBFKernel(ard_num_dims=x.shape[-1], batch_shape=batch), batch_shape=batch)
    return SingleTaskGP(x, y, covar_module=kernel, mean_module=ConstantMean(batch_shape=batch),
                        outcome_transform=Standardize(m=y.shape[-1]))


class GPSurrogate:
    """Independent GPs on (x in the unit box, y), in one batched model; ``fit`` reuses the last
    hyperparameters of each output as its start."""

    def __init__(self):
        self._hyper: list[Hyper] | None = None  # per output
        self.model: SingleTaskGP | None = None
        self.factor: Factor | None = None  # the model's kernel matrix factorized, for its predictions
        self.notes: list[str] = []  # the fallbacks the last fit took

    def fit(self, x: np.ndarray, y: np.ndarray) -> SingleTaskGP:
        self.notes = []
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise SurrogateError("training data that are not finite")
        xt, yt = torch.as_tensor(x, dtype=DTYPE), torch.as_tensor(y, dtype=DTYPE)
        n_out = y.shape[1]
        warm = [self._hyper[m] if self._hyper is not None and m < len(self._hyper) else None  # a new output: cold
                for m in range(n_out)]
        with single_threaded():
            gp = _new_gp(xt, yt)
            what = "warm-started joint fit" if any(h is not None for h in warm) else "joint fit"
            try:
                _fitted(gp, warm)
                factor = Factor(gp)
            except NUMERICAL_ERRORS as exc:
                first = f"{what} of all outputs: {_describe(exc)}; each output fitted alone"
                hyper = [self._fit_one(xt, yt[:, m : m + 1], m, warm[m]) for m in range(n_out)]
                self.notes.insert(0, first)
                gp = _new_gp(xt, yt)
                _loaded(gp, hyper)
                try:
                    factor = Factor(gp)
                except NUMERICAL_ERRORS as exc2:  # each output alone was usable: a bug, not numerics
                    raise SurrogateError(f"the outputs' fits do not combine: {_describe(exc2)}") from exc2
        self._hyper = _split(gp)
        self.model, self.factor = gp, factor
        return gp

    def _fit_one(self, x: torch.Tensor, y: torch.Tensor, m: int, warm: Hyper | None) -> Hyper:
        """The hyperparameters of the first of the fallback chain that gives a usable GP for output ``m``."""
        attempts = [("warm-started fit", lambda gp: _fitted(gp, [warm]))] if warm is not None else []
        attempts += [("fit from fresh hyperparameters", lambda gp: _fitted(gp, [None])),
                     ("fit from random hyperparameters", lambda gp: _fitted(gp, [None], random_start=m + 1))]
        if warm is not None:
            attempts.append(("last good hyperparameters, not refitted", lambda gp: _loaded(gp, [warm])))
        attempts.append(("fixed prior hyperparameters, not refitted", _fixed))
        failures = []
        for what, attempt in attempts:
            gp = _new_gp(x, y)
            try:
                attempt(gp)
                Factor(gp)
            except NUMERICAL_ERRORS as exc:
                failures.append(f"{what}: {_describe(exc)}")
                continue
            if failures:
                self.notes.append(f"GP of objective {m + 1}: {'; '.join(failures)}; used the {what}")
            return _split(gp)[0]
        raise SurrogateError(f"GP of objective {m + 1}: {'; '.join(failures)}")

    def predict(self, x: np.ndarray, output: int | Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation, each (n, m); with ``output``, of that one, each
        (n,), or of those (``Factor.predict``)."""
        return self.factor.predict(x, output)

    def log_likelihood(self) -> np.ndarray:
        """Per output, the fitted model's log marginal likelihood of its targets (``Factor.log_likelihood``)."""
        return self.factor.log_likelihood()


def _fitted(gp: SingleTaskGP, warm: list[Hyper | None], random_start: int | None = None) -> None:
    """ML-II (``fit_ml2``). An output with ``warm`` hyperparameters starts from the likeliest of:
    those, those with lengthscales clamped to ``WARM_LENGTHSCALE_MAX``, and the fresh start (and the
    fit is bounded to ``WARM_MAXITER`` iterations when every output has warm ones); the others from
    the fresh start: gpytorch's initial values or, with ``random_start``, random lengthscales."""
    x = gp.train_inputs[0]
    x = x[0] if x.dim() == 3 else x  # a multi-output model holds the inputs once per output
    y = gp.train_targets.view(gp.num_outputs, -1)  # the standardized targets
    d = x.shape[-1]
    fresh = []
    for m in range(len(warm)):
        h = Hyper.default(d)
        if random_start is not None:  # log-uniform in [0.05, 2], reproducible
            h.lengthscale = 0.05 * 40.0 ** np.random.default_rng(random_start + m).random(d)
        fresh.append(h)
    start = [h if h is not None else f for h, f in zip(warm, fresh)]
    if any(h is not None for h in warm):  # per output the likeliest of: warm, warm pulled back, fresh
        pulled = [Hyper(np.minimum(h.lengthscale, WARM_LENGTHSCALE_MAX), h.outputscale, h.noise, h.constant)
                  for h in start]
        start = best_start(x, y, start, pulled, fresh)
    bounded = all(h is not None for h in warm)
    fitted = fit_ml2(x, y, start, maxiter=WARM_MAXITER if bounded else None, ftol=WARM_FTOL if bounded else None)
    _loaded(gp, fitted)


def _loaded(gp: SingleTaskGP, hyper: list[Hyper | None]) -> None:
    """Per-output hyperparameters into the model (batched over outputs, or one output alone);
    outputs without any keep theirs."""
    base, scale, n_out = gp.covar_module.base_kernel, gp.covar_module, gp.num_outputs
    values = [v.detach().clone() for v in (base.lengthscale, scale.outputscale, gp.likelihood.noise,
                                             gp.mean_module.constant)]
    ls, os_, noise, const = (v.reshape(n_out, -1) for v in values)
    for m, h in enumerate(hyper):
        if h is not None:
            ls[m] = torch.as_tensor(h.lengthscale, dtype=DTYPE)
            os_[m], noise[m], const[m] = h.outputscale, max(h.noise, NOISE_MIN), h.constant
    shaped = [new.reshape(old.shape) for new, old in zip((ls, os_, noise, const), values)]
    base.lengthscale, scale.outputscale, gp.likelihood.noise, gp.mean_module.constant = shaped
    gp.eval()


def _fixed(gp: SingleTaskGP) -> None:
    d = gp.train_inputs[0].shape[-1]  # (n, d), or (outputs, n, d)
    _loaded(gp, [Hyper(np.full(d, FIXED_LENGTHSCALE), 1.0, FIXED_NOISE, 0.0)] * gp.num_outputs)


class Factor:
    """A fitted model's kernel matrix K + σ² I factorized once (linear_operator's ``psd_safe_cholesky``,
    as gpytorch's), and the posterior mean and variance of its latent functions from it.

    gpytorch's own predictive caches cost ~5x this (at 1000 points and four outputs it factorizes
    twice and inverts a triangle, ~270 ms against ~60 ms); the kernel, mean and outcome transform
    are still the model's modules, so the predictions are the model's (equal to gpytorch's posterior
    to rounding, tested). Raises ``NotPSDError`` when K has no factor even with jitter and
    ``NanError`` when the model's posterior at (~20 of) its training points is not finite: a model
    is usable when both pass. ``chol`` also serves botorch's pathwise update (Thompson samples).
    """

    def __init__(self, gp: SingleTaskGP):
        self.gp = gp
        x = gp.train_inputs[0]
        self.x = x[0] if x.dim() == 3 else x  # a multi-output model holds the inputs once per output
        n_out, n = gp.num_outputs, self.x.shape[0]
        with torch.no_grad():
            k = gp.covar_module(self.x).to_dense().reshape(n_out, n, n).clone()
            k.diagonal(dim1=-2, dim2=-1).add_(gp.likelihood.noise.reshape(n_out, 1))
            self.chol = psd_safe_cholesky(k)
            del k
            resid = gp.train_targets.reshape(n_out, n) - gp.mean_module(self.x).reshape(n_out, n)
            self.alpha = torch.cholesky_solve(resid.unsqueeze(-1), self.chol)  # (m, n, 1)
            # log N(resid; 0, K) per output, of the standardized targets
            self._log_evidence = (-0.5 * (resid.unsqueeze(-1) * self.alpha).sum((-1, -2))
                                  - torch.log(torch.diagonal(self.chol, dim1=-2, dim2=-1)).sum(-1)
                                  - 0.5 * n * math.log(2 * math.pi))
        mu, sd = self.predict(self.x[:: max(1, n // 20)].numpy())
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(sd))):
            raise NanError("the posterior is not finite")

    def log_likelihood(self) -> np.ndarray:
        """Per output, the log marginal likelihood of its training targets under the fitted
        hyperparameters, in the outputs' own units (that of the standardized targets less n log of
        the standardization's scale), so that models of differently transformed targets compare
        once each adds its transform's log Jacobian."""
        n = self.x.shape[0]
        std = self.gp.outcome_transform.stdvs.reshape(-1)
        return (self._log_evidence - n * torch.log(std)).numpy()

    def predict(self, x: np.ndarray, output: int | Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation of the latent functions, each (n, m), in the
        outputs' own units; with ``output`` an index, of that output alone, each (n,); with a
        sequence of indices, of those outputs, each (n, len(output))."""
        gp, n_out = self.gp, self.gp.num_outputs
        xq = torch.as_tensor(x, dtype=DTYPE)
        single = isinstance(output, (int, np.integer))
        if output is None:
            pick = slice(None)
        elif single:
            pick = slice(int(output), int(output) + 1)
        else:
            pick = torch.as_tensor(list(output), dtype=torch.long)
        with torch.no_grad():
            kq = gp.covar_module(xq, self.x).to_dense().reshape(n_out, len(xq), -1)[pick]  # (m, q, n)
            mean = gp.mean_module(xq).reshape(n_out, -1)[pick] + (kq @ self.alpha[pick]).squeeze(-1)
            v = torch.linalg.solve_triangular(self.chol[pick], kq.transpose(-1, -2), upper=False)  # (m, n, q)
            prior = gp.covar_module(xq, diag=True).reshape(n_out, -1)[pick]
            var = (prior - (v**2).sum(-2)).clamp_min_(0.0)
            if output is None:
                mean, var = gp.outcome_transform.untransform(mean.T, var.T)
                return mean.numpy(), var.sqrt().numpy()
            t = gp.outcome_transform  # Standardize: y = mean + std f
            std, mu = t.stdvs.reshape(-1, 1)[pick], t.means.reshape(-1, 1)[pick]
            mean, sd = (mu + std * mean).T.numpy(), (std * var.sqrt()).T.numpy()
            return (mean[:, 0], sd[:, 0]) if single else (mean, sd)


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}" + (f" ({text[0][:160]})" if text else "")


def _split(gp: SingleTaskGP) -> list[Hyper]:
    """Each output's kernel, mean and noise parameters; the training data and the outcome scaling
    are refit."""
    n_out = gp.num_outputs
    ls, os_, noise, const = (v.detach().numpy().reshape(n_out, -1) for v in (
        gp.covar_module.base_kernel.lengthscale, gp.covar_module.outputscale, gp.likelihood.noise,
        gp.mean_module.constant))
    return [Hyper(ls[m].copy(), float(os_[m, 0]), float(noise[m, 0]), float(const[m, 0])) for m in range(n_out)]
