"""Gaussian-process surrogates: one botorch SingleTaskGP per objective (paper Algorithm 1, step 5).

Constant mean, anisotropic squared-exponential (RBF with ARD) kernel with an output scale,
hyperparameters by maximum marginal likelihood at every iteration. The optimization of each
iteration starts from the previous iteration's optimum, which keeps refits to a few L-BFGS steps,
with lengthscales above ``WARM_LENGTHSCALE_MAX`` pulled back to it: with the first handful of
points a dimension often looks irrelevant and its lengthscale runs off to ~1e3 on the unit box,
where the likelihood is flat in it, so a plain warm start would keep it there for good.

A fit that fails numerically (``ModelFittingError``, a kernel matrix that is not positive definite,
NaN in the likelihood, a posterior that is not finite) is retried from fresh hyperparameters, then
from random ones; after that the last good hyperparameters are used without refitting, and last a
fixed prior (``FIXED_LENGTHSCALE``, ``FIXED_NOISE``). Each fallback is noted in ``notes``; only when
none of them gives a usable model does ``fit`` raise ``SurrogateError``.
"""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import torch
from botorch.exceptions import InputDataWarning, OptimizationWarning
from botorch.exceptions.errors import ModelFittingError
from botorch.fit import fit_gpytorch_mll
from botorch.models import ModelListGP, SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean
from gpytorch.mlls import ExactMarginalLogLikelihood
from linear_operator.utils.errors import NanError, NotPSDError

from adaptive_mpc.errors import AdaptiveMPCError

DTYPE = torch.float64
WARM_LENGTHSCALE_MAX = 5.0  # on the unit box: nearly flat, yet the likelihood still has a slope there
FIXED_LENGTHSCALE = 0.3  # the last resort: smooth on the unit box, and local enough to follow the data
FIXED_NOISE = 1e-2  # of the standardized outcome: keeps any kernel matrix of distinct points invertible
#: what a numerically failed fit or posterior raises (all else is a bug and propagates)
NUMERICAL_ERRORS = (ModelFittingError, NotPSDError, NanError, torch.linalg.LinAlgError)


class SurrogateError(AdaptiveMPCError, RuntimeError):
    """No usable GP for the data: every fit and fallback failed numerically."""


@contextlib.contextmanager
def single_threaded_torch():
    """GP systems of up to ~1000 points gain nothing from intra-op threads, and lose several-fold
    when other processes (the evaluation workers) hold the cores: run the optimizer's math on one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _new_gp(x: torch.Tensor, y: torch.Tensor) -> SingleTaskGP:
    kernel = ScaleKernel(RBFKernel(ard_num_dims=x.shape[-1]))
    return SingleTaskGP(x, y, covar_module=kernel, mean_module=ConstantMean(), outcome_transform=Standardize(m=1))


class GPSurrogate:
    """Independent GPs on (x in the unit box, y); ``fit`` reuses the last hyperparameters as start."""

    def __init__(self):
        self._hyper: list[dict] | None = None
        self.model: ModelListGP | None = None
        self.notes: list[str] = []  # the fallbacks the last fit took

    def fit(self, x: np.ndarray, y: np.ndarray) -> ModelListGP:
        self.notes = []
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise SurrogateError("training data that are not finite")
        xt = torch.as_tensor(x, dtype=DTYPE)
        models = [self._fit_one(xt, torch.as_tensor(y[:, m : m + 1], dtype=DTYPE), m) for m in range(y.shape[1])]
        self._hyper = [_hyperparameters(gp) for gp in models]
        self.model = ModelListGP(*models)
        return self.model

    def _fit_one(self, x: torch.Tensor, y: torch.Tensor, m: int) -> SingleTaskGP:
        """The first of the fallback chain that gives a usable GP for objective ``m``."""
        warm = self._hyper[m] if self._hyper is not None and m < len(self._hyper) else None  # a new output: cold
        attempts = [("warm-started fit", lambda gp: _fitted(gp, warm))] if warm is not None else []
        attempts += [("fit from fresh hyperparameters", lambda gp: _fitted(gp, None)),
                     ("fit from random hyperparameters", lambda gp: _fitted(gp, None, random_start=m + 1))]
        if warm is not None:
            attempts.append(("last good hyperparameters, not refitted", lambda gp: _loaded(gp, warm)))
        attempts.append(("fixed prior hyperparameters, not refitted", _fixed))
        failures = []
        for what, attempt in attempts:
            gp = _new_gp(x, y)
            try:
                attempt(gp)
                _check_posterior(gp, x)
            except NUMERICAL_ERRORS as exc:
                failures.append(f"{what}: {_describe(exc)}")
                continue
            if failures:
                self.notes.append(f"GP of objective {m + 1}: {'; '.join(failures)}; used the {what}")
            return gp
        raise SurrogateError(f"GP of objective {m + 1}: {'; '.join(failures)}")

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation, each (n, m)."""
        with torch.no_grad():
            post = self.model.posterior(torch.as_tensor(x, dtype=DTYPE))
            return post.mean.numpy(), post.variance.clamp_min(0).sqrt().numpy()


def _fitted(gp: SingleTaskGP, warm: dict | None, random_start: int | None = None) -> None:
    base = gp.covar_module.base_kernel
    if warm is not None:
        gp.load_state_dict(warm, strict=False)
        base.lengthscale = base.lengthscale.detach().clamp(max=WARM_LENGTHSCALE_MAX)
    elif random_start is not None:  # log-uniform in [0.05, 2], reproducible
        u = np.random.default_rng(random_start).random(base.lengthscale.shape)
        base.lengthscale = torch.as_tensor(0.05 * 40.0**u, dtype=DTYPE)
    mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (InputDataWarning, OptimizationWarning, RuntimeWarning))
        fit_gpytorch_mll(mll, max_attempts=2)  # botorch's retries restart from the same point here
    gp.eval()


def _loaded(gp: SingleTaskGP, hyper: dict) -> None:
    gp.load_state_dict(hyper, strict=False)
    gp.eval()


def _fixed(gp: SingleTaskGP) -> None:
    gp.covar_module.base_kernel.lengthscale = torch.full_like(gp.covar_module.base_kernel.lengthscale,
                                                              FIXED_LENGTHSCALE)
    gp.covar_module.outputscale = torch.tensor(1.0, dtype=DTYPE)
    gp.likelihood.noise = torch.tensor([FIXED_NOISE], dtype=DTYPE)
    gp.eval()


def _check_posterior(gp: SingleTaskGP, x: torch.Tensor) -> None:
    """A model is usable when its posterior at (~20 of) the training points is finite: this factorizes
    the kernel matrix once, and the factor is cached for the acquisition."""
    with torch.no_grad():
        post = gp.posterior(x[:: max(1, len(x) // 20)])
        ok = torch.isfinite(post.mean).all() and torch.isfinite(post.variance).all()
    if not ok:
        raise NanError("the posterior is not finite")


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}" + (f" ({text[0][:160]})" if text else "")


def _hyperparameters(gp: SingleTaskGP) -> dict:
    """Kernel, mean and noise parameters only: the training data and the outcome scaling are refit."""
    return {k: v.clone() for k, v in gp.state_dict().items()
            if not k.startswith("outcome_transform") and "train" not in k}
