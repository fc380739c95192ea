"""Hash regression of the optimizers, as pymoo's tests of its algorithms: for a fixed seed each
optimizer proposes the points it proposed when its digest was recorded, over a few ask/tell rounds
on three spheres with a crash ball (NaN objectives, steps and margins told).

A digest is of the asked points rounded to ``DECIMALS``. The MOBO variants' proposals go through
GP fits and acquisition optimizers that turn the last bits of the BLAS code path into other points:
on the recording machine three of their ten digests changed under ``MKL_CBWR=COMPATIBLE``, ``AVX``
or ``SSE4_2`` and under ``OPENBLAS_CORETYPE=Sandybridge``, none of the other optimizers'. So the
MOBO variants' digests guard the machine that recorded them, run there before and after a change
(``-m slow``); the others' run by default. A change meant to change the proposals records the
digests again: ``python tests/tuning/test_optimizer_hashes.py`` prints them."""

import hashlib

import numpy as np
import pytest

from adaptive_mpc.tuning.optimizers import MOBO_VARIANTS, OPTIMIZERS, PEERS, make_optimizer

DIM = 5
DECIMALS = 6
BATCHES = (5, 3, 2)  # a MOBO variant's initial design, then two asks of its models
CENTRES = np.array([[0.25, 0.30, 0.70, 0.35, 0.60], [0.75, 0.25, 0.30, 0.60, 0.35], [0.40, 0.75, 0.55, 0.25, 0.70]])
CRASH_CENTRE, CRASH_RADIUS = np.array([0.7, 0.3, 0.6, 0.4, 0.5]), 0.6  # about a quarter of the box
FULL_STEPS = 1000.0
NAMES = [name for name in OPTIMIZERS if name not in PEERS]  # Optuna's proposals are Optuna's to keep

#: recorded at 854766c, before the MOBO variants were composed of strategies (the same digests after)
DIGESTS = {
    "Rand": "12600ffe19a29642",
    "Grid": "a877e053fd50fb6c",
    "NSGA-II": "27fa7f35d46c9d87",
    "MOPSO": "47662a16f2204bf9",
    "MOPSO-MC": "83d041ba647b870a",
    "TSEMO-1-C": "0f6b48cd00d49d60",
    "TSEMO-A-C": "58994b77602e6e0f",
    "TSEMO-1-VDP": "c843c716bcf061a6",
    "TSEMO-A-VDP": "75a4be2e1635354c",
    "EIM-1-VDP": "80a6db1bb2ad3171",
    "qLogNEHVI-A-VDP": "26c582c57c3fbaf0",
    "TSEMO-1-VDPF": "1de270c62c858500",
    "TSEMO-A-VDPF": "9aed2bc5a8faa9ac",
    "qLogNEHVI-A-VDPF": "275f95e679d8c811",
    "TSEMO-A-VDPF-warp": "804e844a80460756",
}


def spheres(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """y_i = |x - c_i|^2 / d, NaN inside the crash ball, with steps by how deep a crashed run got
    and margins by how far a finished one stayed outside."""
    y = np.stack([np.sum((x - c) ** 2, axis=1) for c in CENTRES], axis=1) / DIM
    depth = np.sqrt(np.sum((x - CRASH_CENTRE) ** 2, axis=1)) / CRASH_RADIUS
    ok = depth >= 1
    y[~ok] = np.nan
    return y, ok, np.where(ok, FULL_STEPS, np.round(FULL_STEPS * (1 - depth))), np.where(ok, np.clip(depth - 1, 0, 1), np.nan)


def asks_digest(name: str, seed: int = 0) -> str:
    opt = make_optimizer(name, DIM, seed)
    digest = hashlib.sha256()
    for n in BATCHES:
        x = np.asarray(opt.ask(n), dtype=float)
        digest.update(np.array(x.shape).tobytes())
        digest.update((np.round(x, DECIMALS) + 0.0).tobytes())  # + 0.0: -0.0 and 0.0 hash alike
        opt.tell(x, *spheres(x))
    return digest.hexdigest()[:16]


def test_every_optimizer_but_the_peers_has_a_digest():
    assert sorted(DIGESTS) == sorted(NAMES)


@pytest.mark.parametrize("name", [name for name in NAMES if name not in MOBO_VARIANTS])
def test_an_optimizer_proposes_what_it_proposed_when_its_digest_was_recorded(name):
    assert asks_digest(name) == DIGESTS[name]


@pytest.mark.slow
@pytest.mark.parametrize("name", MOBO_VARIANTS)
def test_a_mobo_variant_proposes_on_the_recording_machine_what_it_proposed_there(name):
    assert asks_digest(name) == DIGESTS[name]


if __name__ == "__main__":
    for name in NAMES:
        print(f'    "{name}": "{asks_digest(name)}",')
