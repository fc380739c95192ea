"""Tests of the optional extras (pyproject's ``[project.optional-dependencies]``) skip where the extra is
not installed, and say which extra brings them."""

from importlib.util import find_spec

import pytest

from adaptive_mpc.tuning.optimizers import PEERS
from adaptive_mpc.tuning.optimizers.peers import AX_PEERS

#: the extra that brings each optional module
EXTRA_OF = {"optuna": "peers", "ax": "peers", "ray": "ray"}


def reason(module: str) -> str:
    """Why a test of ``module`` skips (for ``pytest.importorskip`` at a module's top, where the skip
    names the module)."""
    extra = EXTRA_OF[module]
    return f"{module} is not installed: the '{extra}' extra (pip install -e '.[{extra}]')"


def installed(module: str) -> bool:
    """Whether ``module`` is installed, found without importing it (a bare folder of its name, such
    as Ray's /tmp/ray beside a working directory, is a namespace package, not the module)."""
    spec = find_spec(module)
    return spec is not None and spec.origin is not None


def needs(module: str) -> pytest.MarkDecorator:
    """Skip the test where ``module`` is not installed."""
    return pytest.mark.skipif(not installed(module), reason=reason(module))


def peer_module(optimizer: str) -> str:
    """The library a peer optimizer runs on."""
    return "ax" if optimizer in AX_PEERS else "optuna"


def optimizer_params(names) -> list:
    """``names`` for ``parametrize``, each peer marked to skip without the library it runs on."""
    return [pytest.param(name, marks=needs(peer_module(name))) if name in PEERS else name for name in names]
