import numpy as np
import pytest

from adaptive_mpc.reference import ReferencePath, Segment
from adaptive_mpc.scenario import load_scenario


def square_loop(r=20.0, side=50.0):
    seg = [Segment(side), Segment(np.pi / 2 * r, 1 / r)]
    return ReferencePath(seg * 4)


def test_square_loop_closes_and_turns_once():
    p = square_loop()
    gap, dpsi = p.closure_gap_m()
    assert gap < 1e-9 and dpsi < 1e-12
    assert p.turns == 1
    assert p.length_m == pytest.approx(4 * 50 + 2 * np.pi * 20)


def test_sample_is_periodic_with_continuous_heading():
    p = square_loop()
    s = np.array([10.0, 70.0, 123.4])
    a, b = p.sample(s), p.sample(s + p.length_m)
    assert np.allclose(a.x, b.x) and np.allclose(a.y, b.y)
    assert np.allclose(b.psi - a.psi, 2 * np.pi)
    ss = np.linspace(0, 2 * p.length_m, 5000)
    assert np.max(np.abs(np.diff(p.sample(ss).psi))) < 0.01


def test_offset_lane_of_a_left_loop_is_longer_on_the_right():
    p = square_loop()
    lane = p.offset(-1.75)
    assert lane.length_m == pytest.approx(p.length_m + 2 * np.pi * 1.75)
    s_lane = np.linspace(0, lane.length_m, 400, endpoint=False)
    ps = lane.sample(s_lane)
    _, lat = p.project(ps.x, ps.y, s_guess=s_lane * p.length_m / lane.length_m)
    assert np.allclose(lat, -1.75, atol=1e-6)


def test_projection_recovers_arc_length_and_offset():
    p = square_loop()
    s_true = np.linspace(0.0, p.length_m - 1e-6, 300)
    lat_true = np.sin(s_true / 7.0)  # within +-1 m of the centre
    ps = p.sample(s_true)
    x = ps.x - lat_true * np.sin(ps.psi)
    y = ps.y + lat_true * np.cos(ps.psi)
    s, lat = p.project(x, y, s_guess=s_true + 1.0)
    assert np.allclose(lat, lat_true, atol=1e-6)
    assert np.allclose(s, s_true, atol=1e-5)


def test_open_path_extends_straight_beyond_its_ends():
    import numpy as np

    from adaptive_mpc.reference import ReferencePath, Segment

    p = ReferencePath([Segment(10.0), Segment(np.pi * 5, 0.1)], closed=False)
    ps = p.sample(np.array([-2.0, p.length_m, p.length_m + 3.0]))
    assert np.allclose([ps.x[0], ps.y[0]], [-2.0, 0.0])
    assert np.allclose([ps.x[1], ps.y[1], ps.psi[1]], [20.0, 10.0, np.pi / 2])
    # past the end: along the end tangent, no wrap to the start, no more curvature
    assert np.allclose([ps.x[2], ps.y[2], ps.psi[2], ps.kappa[2]], [20.0, 13.0, np.pi / 2, 0.0])


@pytest.mark.parametrize("closed", [True, False])
def test_max_abs_curvature_over_a_window_matches_dense_sampling(urban, closed):
    lane = urban.road.centreline().offset(-1.75)
    path = lane if closed else ReferencePath(lane.segments, closed=False)
    rng = np.random.default_rng(0)
    for _ in range(200):
        s0 = float(rng.uniform(-50.0, 2 * path.length_m))
        s1 = s0 + float(rng.uniform(0.0, 120.0))
        s = np.linspace(s0, s1, 4000)
        dense = float(np.max(np.abs(path.sample(s).kappa)))
        got = path.max_abs_curvature(s0, s1)
        # the loop's shortest segment (40 m) is far longer than the sampling's spacing (<= 3 cm)
        assert got == pytest.approx(dense, abs=1e-12)


def _newton_projection(path, x, y, s_guess, window_m=25.0):
    """The projection before its closed form: Newton iterations on the tangency condition, started at
    s_guess and clamped to the window; also the final tangential residual (converged: < 1e-9)."""
    s = np.asarray(s_guess, dtype=float) + np.zeros_like(x)
    lo, hi = s - window_m, s + window_m
    for it in range(6):
        ps = path.sample(s)
        dx, dy = x - ps.x, y - ps.y
        c, sn = np.cos(ps.psi), np.sin(ps.psi)
        along = dx * c + dy * sn
        lat = -dx * sn + dy * c
        if it == 5 or np.all(np.abs(along) < 1e-9):
            break
        s = np.minimum(np.maximum(s + along / np.maximum(1.0 - ps.kappa * lat, 0.1), lo), hi)
    return s, lat, np.abs(along)


def _projection_paths(scenario):
    sc, _ = load_scenario(scenario)
    return sc.road.centreline().offset(-sc.road.lane_width_m / 2)


PROJECTION_CASES = {
    # path, lateral spread of the points (m), spread of s_guess about the point's s (m; None: s_guess 0)
    "urban": (lambda: _projection_paths("urban"), 8.0, 20.0),
    "urban_ring": (lambda: _projection_paths("urban_ring"), 8.0, 20.0),
    "urban_sweep": (lambda: _projection_paths("urban_sweep"), 8.0, 20.0),
    "highway": (lambda: ReferencePath([Segment(200.0), Segment(60.0, 1 / 400), Segment(60.0, -1 / 400),
                                       Segment(200.0)], -50.0, 3.5, 0.0, closed=False), 8.0, 20.0),
    # a Reeds-Shepp-like leg: arcs of the minimum turning radius and short straights, projected from 0
    "parking": (lambda: ReferencePath([Segment(2.0, 1 / 5.5), Segment(1.2), Segment(3.5, -1 / 5.5),
                                       Segment(0.8, 1 / 5.5)], 1.0, -2.0, 0.3, closed=False), 3.0, None),
}


@pytest.mark.parametrize("case", list(PROJECTION_CASES))
def test_closed_form_projection_equals_newton_where_it_converged(case):
    make, lat_spread, guess_spread = PROJECTION_CASES[case]
    p = make()
    rng = np.random.default_rng(3)
    n = 3000
    beyond = 0.0 if p.closed else 5.0  # an open path's straight extensions
    s_true = rng.uniform(-beyond, p.length_m + beyond, n)
    if p.closed:
        s_true += p.length_m * rng.integers(-1, 2, n)  # laps before and after
    lat_true = rng.uniform(-lat_spread, lat_spread, n)
    ps = p.sample(s_true)
    x, y = ps.x - lat_true * np.sin(ps.psi), ps.y + lat_true * np.cos(ps.psi)
    guess = np.zeros(n) if guess_spread is None else s_true + rng.uniform(-guess_spread, guess_spread, n)
    s, lat = p.project(x, y, guess)
    s_newton, lat_newton, residual = _newton_projection(p, x, y, guess)
    converged = residual < 1e-9
    assert np.all(np.abs(s - guess) <= 25.0)
    assert np.max(np.abs(s - s_newton)[converged]) < 1e-9
    assert np.max(np.abs(lat - lat_newton)[converged]) < 1e-9

    def distance(s_):
        q = p.sample(s_)
        return np.hypot(x - q.x, y - q.y)

    d = distance(s)
    # elsewhere (points of the parking leg far from s = 0: Newton's 6 steps did not reach the
    # tangency) the closed form is nearer, and nowhere farther than a dense search of the window
    assert np.all(d <= distance(s_newton) + 1e-12)
    grid = guess[:, None] + np.linspace(-25.0, 25.0, 2001)
    q = p.sample(grid)
    dense = np.min(np.hypot(x[:, None] - q.x, y[:, None] - q.y), axis=1)
    assert np.all(d <= dense + 1e-12)
    assert np.all(dense - d <= 0.0125)  # half the grid's spacing: the path has unit speed


def test_projection_stays_in_its_window_and_keeps_scalar_shapes():
    p = square_loop()
    # the start of the loop seen from its end: the window, not the nearest point, decides the lap
    s, lat = p.project(1.0, 0.5, s_guess=p.length_m - 2.0, window_m=5.0)
    assert s.shape == () and lat.shape == ()
    assert float(s) == pytest.approx(p.length_m + 1.0) and float(lat) == pytest.approx(0.5)
    # a point beyond the window is clamped to the window's edge, its offset taken there
    s, _ = p.project(30.0, 0.0, s_guess=10.0, window_m=5.0)
    assert float(s) == pytest.approx(15.0)
