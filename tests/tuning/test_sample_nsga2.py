"""The array NSGA-II used on TSEMO's Thompson samples: as good as pymoo's NSGA2, and it keeps to
the constraint."""

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.core.problem import Problem
from pymoo.indicators.hv import HV
from pymoo.optimize import minimize
from pymoo.problems import get_problem

from adaptive_mpc.tuning.optimizers.sample_nsga2 import nsga2

DTLZ2 = get_problem("dtlz2", n_var=5, n_obj=3)
HV11 = HV(ref_point=np.full(3, 1.1))


class _Problem(Problem):
    def __init__(self):
        super().__init__(n_var=5, n_obj=3, xl=0.0, xu=1.0)

    def _evaluate(self, x, out, *args, **kwargs):
        out["F"] = DTLZ2.evaluate(x)


def test_the_final_population_is_as_good_as_pymoos_nsga2():
    ours = [HV11(nsga2(DTLZ2.evaluate, 5, 3, 100, 50, np.random.default_rng(s))[1]) for s in range(3)]
    theirs = [HV11(minimize(_Problem(), NSGA2(pop_size=100), ("n_gen", 50), seed=s).pop.get("F")) for s in range(3)]
    assert np.median(ours) >= np.median(theirs) - 0.01, (ours, theirs)
    assert min(ours) > 0.6  # a random population of 100 reaches ~0.3


def test_a_constrained_run_ends_feasible_where_feasible_points_exist():
    def fn(x):  # x0 <= 0.3 feasible
        return np.column_stack([DTLZ2.evaluate(x), 0.3 - x[:, 0]])

    x, f, ok = nsga2(fn, 5, 3, 60, 30, np.random.default_rng(0), constrained=True)
    assert x.shape == (60, 5) and f.shape == (60, 3)
    assert ok.all() and np.all(x[:, 0] <= 0.3)


def test_the_same_generator_seed_gives_the_same_population():
    a = nsga2(DTLZ2.evaluate, 5, 3, 20, 5, np.random.default_rng(7))[0]
    b = nsga2(DTLZ2.evaluate, 5, 3, 20, 5, np.random.default_rng(7))[0]
    assert np.array_equal(a, b)
