"""MOPSO with the settings of the MATLAB implementation the paper ran (MOPSO-MC)."""

import numpy as np
import pytest

from adaptive_mpc.tuning.optimizers import make_optimizer
from adaptive_mpc.tuning.optimizers.mopso import MOPSOMartinezCagigal, crowding_distance


def _swarm_after_one_generation(seed=0):
    opt = make_optimizer("MOPSO-MC", 5, seed)
    x = opt.ask(100)
    y = np.column_stack([x[:, 0], 1 - x[:, 0] + x[:, 1], x[:, 2]])
    opt.tell(x, y, np.ones(100, dtype=bool))
    return opt


def test_one_leader_for_the_whole_swarm_and_the_velocity_clamped_to_five_percent():
    opt = _swarm_after_one_generation()
    leaders = opt._leaders()
    assert np.all(leaders == leaders[0])
    assert any(np.allclose(leaders[0], r) for r in opt.rep_x)
    opt.ask(100)
    assert np.abs(opt.v).max() <= 0.05 + 1e-12
    assert np.all((opt.x >= 0) & (opt.x <= 1))


def test_the_swarm_is_mutated_by_thirds():
    opt = MOPSOMartinezCagigal(5, seed=1, n_pop=99, n_gen=50)
    x = np.full((99, 5), 0.5)

    def changed(m):
        return np.flatnonzero(np.any(m != 0.5, axis=1))

    opt.generation = 0
    moved = changed(opt._mutated(x))
    assert not np.any(moved < 33)  # the first third as it is
    assert np.sum((moved >= 33) & (moved < 66)) == round(0.5 * 33)  # half of the second
    assert np.sum(moved >= 66) == 33  # all of the last at the start: (1 - 0)^(5 d)
    opt.generation = 25
    assert np.sum(changed(opt._mutated(x)) >= 66) == round(0.5 ** 25 * 33)  # none half way through


def test_a_full_repository_loses_its_most_crowded_points():
    f = np.array([[0.0, 1.0], [0.5, 0.5], [0.51, 0.49], [0.52, 0.48], [1.0, 0.0]])
    d = crowding_distance(f)
    assert np.isinf(d[0]) and np.isinf(d[-1]) and d[2] == d[1:4].min()
    opt = MOPSOMartinezCagigal(2, seed=0, n_pop=5, n_rep=4)
    opt._update_repository(f.copy(), f)
    assert len(opt.rep_f) == 4 and not any(np.allclose(r, f[2]) for r in opt.rep_f)


def test_mopso_mc_calibrates_dtlz2(tmp_path):
    from adaptive_mpc.tuning.calibrate import Calibration, CalibrationSettings

    cfg = CalibrationSettings(scenario="dtlz2", optimizer="MOPSO-MC", seed=0, budget_evals=200, out=tmp_path / "t.json",
                            backend="serial", declared_overhead_s=0.0)
    summary = Calibration(cfg).run()
    assert summary.evaluations == 200 and summary.iterations == 2 and summary.hypervolume > 0


@pytest.mark.parametrize("seed", [0, 3])
def test_mopso_mc_is_reproducible(seed):
    a, b = _swarm_after_one_generation(seed), _swarm_after_one_generation(seed)
    assert np.array_equal(a.ask(100), b.ask(100))
