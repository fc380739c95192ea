"""Gaussian-process surrogates: one botorch SingleTaskGP per objective (paper Algorithm 1, step 5).

Constant mean, anisotropic squared-exponential (RBF with ARD) kernel with an output scale,
hyperparameters by maximum marginal likelihood at every iteration. The optimization of each
iteration starts from the previous iteration's optimum, which keeps refits to a few L-BFGS steps,
with lengthscales above ``WARM_LENGTHSCALE_MAX`` pulled back to it: with the first handful of
points a dimension often looks irrelevant and its lengthscale runs off to ~1e3 on the unit box,
where the likelihood is flat in it, so a plain warm start would keep it there for good.
"""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import torch
from botorch.exceptions import InputDataWarning, OptimizationWarning
from botorch.fit import fit_gpytorch_mll
from botorch.models import ModelListGP, SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean
from gpytorch.mlls import ExactMarginalLogLikelihood

DTYPE = torch.float64
WARM_LENGTHSCALE_MAX = 5.0  # on the unit box: nearly flat, yet the likelihood still has a slope there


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

    def fit(self, x: np.ndarray, y: np.ndarray) -> ModelListGP:
        xt = torch.as_tensor(x, dtype=DTYPE)
        models = []
        for m in range(y.shape[1]):
            gp = _new_gp(xt, torch.as_tensor(y[:, m : m + 1], dtype=DTYPE))
            if self._hyper is not None:
                gp.load_state_dict(self._hyper[m], strict=False)
                base = gp.covar_module.base_kernel
                base.lengthscale = base.lengthscale.detach().clamp(max=WARM_LENGTHSCALE_MAX)
            mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", (InputDataWarning, OptimizationWarning, RuntimeWarning))
                fit_gpytorch_mll(mll)
            models.append(gp)
        self._hyper = [_hyperparameters(gp) for gp in models]
        self.model = ModelListGP(*models)
        return self.model

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and standard deviation, each (n, m)."""
        with torch.no_grad():
            post = self.model.posterior(torch.as_tensor(x, dtype=DTYPE))
            return post.mean.numpy(), post.variance.clamp_min(0).sqrt().numpy()


def _hyperparameters(gp: SingleTaskGP) -> dict:
    """Kernel, mean and noise parameters only: the training data and the outcome scaling are refit."""
    return {k: v.clone() for k, v in gp.state_dict().items()
            if not k.startswith("outcome_transform") and "train" not in k}
