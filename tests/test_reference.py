import numpy as np
import pytest

from adaptive_mpc.reference import ReferencePath, Segment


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
