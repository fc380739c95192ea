"""An optimizer's math on one core: the evaluation workers and the other runs of a benchmark hold
the others, and a library's second thread waiting for a busy core costs several-fold."""

from __future__ import annotations

import contextlib
import sys

from threadpoolctl import ThreadpoolController

_BLAS: ThreadpoolController | None = None


@contextlib.contextmanager
def one_core():
    """Torch's intra-op threads (where torch is loaded) and the BLAS libraries' held to one while
    inside. The calibration loop asks and tells every optimizer so, a peer's library too: beside a
    busy process on a two-core machine Ax's model-based ask took 2.4-4.7 times as long with torch's
    own threads as on one core (tools/bench_peer_ask.py). Changes no result beyond the rounding of
    a reduction's order."""
    global _BLAS
    if _BLAS is None:  # the libraries loaded by now (numpy's, scipy's); reading them costs ~0.5 ms
        _BLAS = ThreadpoolController()
    torch = sys.modules.get("torch")
    before = None if torch is None else torch.get_num_threads()
    if torch is not None:
        torch.set_num_threads(1)
    try:
        with _BLAS.limit(limits=1, user_api="blas"):
            yield
    finally:
        if torch is not None:
            torch.set_num_threads(before)
