import math

import numpy as np
import pytest

import foamlab
from foamlab import Simulator, SolverError
from foamlab.sim import fem
from foamlab.hands.meshing import box_mesh

from conftest import make_finger


def _taut_state(sim, seed=0):
    """A deformed, non-equilibrium state with every tendon taut."""
    rng = np.random.default_rng(seed)
    a = np.full(sim.hand.n_tendons, 0.05)
    x = sim.rest + rng.normal(scale=1e-4, size=sim.rest.shape)
    return x, a


def test_gradient_matches_finite_differences(finger):
    sim = Simulator(finger)
    x, a = _taut_state(sim)
    f = np.random.default_rng(1).normal(size=x.shape) * 1e-3
    g = sim.gradient(x, a, forces=f)
    rng = np.random.default_rng(2)
    h = 1e-7
    for _ in range(25):
        i, k = rng.integers(sim.n_nodes), rng.integers(3)
        xp, xm = x.copy(), x.copy()
        xp[i, k] += h
        xm[i, k] -= h
        fd = (sim.energy(xp, a, forces=f) - sim.energy(xm, a, forces=f)) / (2 * h)
        assert fd == pytest.approx(g[i, k], rel=1e-5, abs=1e-6 * np.abs(g).max())


def test_hessian_matches_finite_differences(finger):
    sim = Simulator(finger)
    x, a = _taut_state(sim, seed=3)
    H = sim.hessian(x, a).toarray()
    assert np.allclose(H, H.T)
    h = 1e-8
    rng = np.random.default_rng(4)
    for j in rng.choice(3 * sim.n_nodes, 12, replace=False):
        xp, xm = x.ravel().copy(), x.ravel().copy()
        xp[j] += h
        xm[j] -= h
        col = (sim.gradient(xp, a) - sim.gradient(xm, a)).ravel() / (2 * h)
        np.testing.assert_allclose(H[:, j], col, rtol=1e-4, atol=1e-5 * np.abs(H).max())


def test_rigid_motion_has_zero_elastic_energy_and_force(finger):
    sim = Simulator(finger)
    theta = 0.7
    R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    R = R @ np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    x = sim.rest @ R.T + [0.01, -0.02, 0.03]
    grad = np.zeros_like(x)
    data = np.zeros(sim._pattern.nnz)
    E = fem.elastic_gradient_hessian(x, sim._tets, sim._Dm_inv, sim._vol, sim._mu, sim._lam,
                                     grad, data, sim._elem_slots, False, False)
    assert abs(E) < 1e-12
    assert np.abs(grad).max() < 1e-8
    # tendons keep their length under rigid motion, so slack ones store nothing
    np.testing.assert_allclose(sim.tendon_lengths(x), sim.rest_lengths, rtol=1e-12)
    assert np.all(sim.tendon_tensions(x, np.zeros(2)) == 0)


def test_rest_state_is_an_equilibrium_without_gravity(finger):
    sim = Simulator(finger, gravity=(0, 0, 0))
    res = sim.solve(np.zeros(2))
    assert res.converged and res.iterations == 0
    np.testing.assert_allclose(res.x, sim.rest)


def test_projected_hessian_is_psd_and_exact_where_definite(finger):
    sim = Simulator(finger, gravity=(0, 0, 0))
    x = sim.rest.copy()
    x[:, :2] *= 0.85                       # lateral compression: element twist modes go negative
    x[:, 0] += 0.002 * np.sin(40 * sim.rest[:, 2])
    a = np.zeros(2)
    H = sim.hessian(x, a).toarray()
    Hp = sim.hessian(x, a, project=True).toarray()
    assert np.linalg.eigvalsh(Hp).min() > -1e-8 * np.abs(Hp).max()
    assert not np.allclose(H, Hp)           # projection did something here ...
    Hr, Hrp = (sim.hessian(sim.rest * [1, 1, 1.01], a, project=p).toarray() for p in (False, True))
    np.testing.assert_allclose(Hr, Hrp, atol=1e-9 * np.abs(Hr).max())  # ... and nothing here


def _cantilever_tip_deflection(nx, n_cross, load=0.02):
    L, b = 0.1, 0.01
    nodes, tets = box_mesh((L, b, b), (nx, n_cross, n_cross))
    pins = np.nonzero(nodes[:, 0] < 1e-12)[0]
    tip = np.nonzero(np.isclose(nodes[:, 0], L))[0]
    hand = foamlab.Hand.from_arrays(nodes, tets, pins=pins, fingertips={"tip": tip})
    sim = Simulator(hand, gravity=(0, 0, 0), force_tol=1e-10)
    f = np.zeros_like(nodes)
    f[tip, 2] = -load / tip.size
    res = sim.solve(np.zeros(0), forces=f)
    assert res.converged
    return -(res.fingertips[0, 2] - hand.rest_fingertips()[0, 2])


def test_cantilever_converges_to_beam_theory_with_refinement():
    m = foamlab.Material.table_i()
    L, b, P = 0.1, 0.01, 0.02
    I = b ** 4 / 12
    kappa = 10 * (1 + m.poisson_ratio) / (12 + 11 * m.poisson_ratio)   # Timoshenko, square section
    exact = P * L ** 3 / (3 * m.youngs_modulus * I) + P * L / (kappa * m.mu * b * b)
    errors = [abs(_cantilever_tip_deflection(10 * n, n) - exact) / exact for n in (2, 4, 8)]
    # linear tets lock in bending (too stiff on coarse meshes); halving h cuts the
    # error about fourfold (second order in the tip deflection)
    assert errors[0] > errors[1] > errors[2]
    assert errors[0] / errors[1] > 2.0 and errors[1] / errors[2] > 2.5
    assert errors[2] < 0.08


def test_fingertip_moves_monotonically_with_contraction(four_finger_sim):
    sim = four_finger_sim
    hand = sim.hand
    i = hand.tendon_names.index("finger1_flexor")
    rest_tip = hand.rest_fingertips()[0]
    dist, res = [], None
    for level in np.linspace(0, 0.5, 11):
        a = np.zeros(hand.n_tendons)
        a[i] = level
        res = sim.solve(a, x0=res)
        assert res.converged
        dist.append(np.linalg.norm(res.fingertips[0] - rest_tip))
    assert np.all(np.diff(dist) > 0)
    assert dist[-1] > 0.03                       # a 50% flexor pull bends the finger by cm
    # the flexor curls finger 1 (at +x) toward the palm centre
    assert res.fingertips[0, 0] < rest_tip[0] - 0.02


def test_every_tendon_at_half_contraction_converges(four_finger_sim):
    res = four_finger_sim.solve(np.full(10, 0.5), strict=True)
    assert res.converged and res.residual <= four_finger_sim.force_tol
    assert np.all(res.tendon_tensions > 0)


def test_random_contractions_over_the_whole_range_converge(four_finger_sim):
    rng = np.random.default_rng(7)
    for _ in range(6):
        res = four_finger_sim.solve(rng.uniform(0, 1, 10))
        assert res.converged, res.message


NO_LIMIT = np.array([np.inf])


def test_a_collapsed_tendon_segment_keeps_the_energy_smooth():
    """When the surface under a tendon folds, two path nodes can meet; |d| has a kink
    there, so segments shorter than 1 um use a smooth length (value and slope match)."""
    from foamlab.sim.fem import SEGMENT_SMOOTHING as delta

    x = np.array([[0.0, 0, 0], [3e-7, -2e-7, 1e-7], [0.01, 0, 0.005]])
    nodes, ptr = np.arange(3), np.array([0, 3])
    rest = np.array([0.02])
    act = np.array([0.9])

    def energy_grad(y):
        grad = np.zeros_like(y)
        E, _ = fem.tendon_terms(y, nodes, ptr, rest, act, 1e5, grad, np.zeros(81), False, NO_LIMIT)
        return E, grad

    E, g = energy_grad(x)
    h = 1e-10
    for k in range(3):
        xp, xm = x.copy(), x.copy()
        xp[1, k] += h
        xm[1, k] -= h
        fd = (energy_grad(xp)[0] - energy_grad(xm)[0]) / (2 * h)
        assert fd == pytest.approx(g[1, k], rel=1e-5, abs=1e-8)
    for L in (0.5 * delta, delta * (1 - 1e-9), delta, 2 * delta):   # continuous at the switch
        y = x.copy()
        y[1] = [L, 0, 0]
        seg = (L * L + delta * delta) / (2 * delta) if L < delta else L
        _, lengths = fem.tendon_terms(y, nodes, ptr, rest, act, 1e5, np.zeros_like(y), np.zeros(81), False,
                                      NO_LIMIT)
        assert lengths[0] == pytest.approx(seg + np.linalg.norm(y[2] - y[1]), rel=1e-12)


def test_warm_start_agrees_with_cold_start(four_finger_sim):
    sim = four_finger_sim
    a = np.linspace(0.05, 0.4, 10)
    cold = sim.solve(a)
    b = a.copy()
    b[3] += 0.05
    warm = sim.solve(b, x0=cold)
    cold_b = sim.solve(b)
    assert warm.converged and cold_b.converged
    np.testing.assert_allclose(warm.fingertips, cold_b.fingertips, atol=1e-6)
    warm_x = sim.solve(b, x0=cold.x)       # a plain array works too
    np.testing.assert_allclose(warm_x.fingertips, cold_b.fingertips, atol=1e-6)


def test_a_warm_start_from_an_older_result_uses_its_own_factorisation(four_finger_sim):
    sim = four_finger_sim
    a = np.linspace(0.05, 0.4, 10)
    older = sim.solve(a)
    sim.solve(a[::-1].copy())                # now the held factorisation is another pose's
    b = a + 0.03
    warm = sim.solve(b, x0=older)
    # primed at `older`, the first step is the implicit-function predictor: a small
    # change converges with few factorisations, to the cold-start answer
    assert warm.converged and warm.factorizations <= 1     # a stale factor needs ~3
    np.testing.assert_allclose(warm.fingertips, sim.solve(b).fingertips, atol=1e-6)


def test_continuation_can_be_switched_off(four_finger_sim):
    sim = four_finger_sim.copy()
    sim.soft_start_force = None               # its softened stages would add their own iterations
    a = np.full(10, 0.4)
    res = sim.solve(a, max_iter=2, continuation=False)
    assert not res.converged and res.continuation_stages == 1 and res.iterations <= 2
    assert sim.solve(a, max_iter=2).continuation_stages > 1


def test_a_soft_start_reaches_the_same_equilibrium(four_finger_sim):
    sim = four_finger_sim.copy()
    a = np.full(10, 0.9)                      # from rest the tendons would pull with ~3,600 N
    soft = sim.solve(a)
    assert soft.converged and "soft start (1 stage" in soft.message
    sim.soft_start_force = None
    plain = sim.solve(a)
    assert plain.converged and "soft" not in plain.message
    np.testing.assert_allclose(soft.fingertips, plain.fingertips, atol=1e-6)
    assert four_finger_sim.copy().soft_start_force == four_finger_sim.soft_start_force


def test_a_warm_start_from_an_equilibrium_is_never_softened(four_finger_sim):
    sim = four_finger_sim.copy()
    start = sim.solve(np.full(10, 0.1))
    far = sim.solve(np.full(10, 0.9), x0=start)          # a big step, but from an equilibrium
    assert far.converged and "soft" not in far.message
    small = sim.solve(np.full(10, 0.12))                  # from rest, tendons pull with under 1,000 N
    assert small.converged and "soft" not in small.message


def _factorisations(sim):
    """Every successful factorisation the simulator has made (priming included)."""
    return sim._factors.factorizations


def test_a_second_warm_start_from_the_same_equilibrium_reuses_its_exact_factor(four_finger_sim):
    """As a fitting loop does after a rejected trial: the exact factor at the start is
    kept aside, not refactorised, and the answer is the same bit for bit."""
    sim, twin = four_finger_sim.copy(), four_finger_sim.copy()
    answers = []
    for s in (sim, twin):
        start = s.solve(np.full(10, 0.3))
        s.fingertip_jacobian(start)                          # the exact factor at start
        first = s.solve(np.full(10, 0.5), x0=start)          # a trial that refactorises
        assert first.converged and first.factorizations >= 1
        if s is twin:
            twin.forget()                                    # twin: no kept factor to reuse
        before = _factorisations(s)
        second = s.solve(np.full(10, 0.45), x0=start)        # the next trial from start
        answers.append((second, _factorisations(s) - before))
    (kept, n_kept), (fresh, n_fresh) = answers
    assert kept.converged and n_kept == n_fresh - 1          # one factorisation saved
    np.testing.assert_array_equal(kept.x, fresh.x)
    third = sim.solve(np.full(10, 0.4), x0=start)            # and again, after a solve in between
    sim.forget()
    np.testing.assert_array_equal(third.x, sim.solve(np.full(10, 0.4), x0=start).x)


def test_the_soft_start_saves_most_factorisations_of_a_cold_anthropomorphic_solve():
    from foamlab.ik.datasets import Dataset

    test = Dataset.load(foamlab.hands.DATA_DIR / "anthropomorphic_test_1k.npz")
    sim = foamlab.Simulator(test.hand)
    used = {}
    for force in (foamlab.sim.simulator.SOFT_START_FORCE, None):
        sim.soft_start_force = force
        solved = [sim.solve(a) for a in test.activations[:3]]
        assert all(res.converged for res in solved)
        used[force] = sum(res.factorizations for res in solved), np.array([res.fingertips for res in solved])
    (soft, tips_soft), (plain, tips_plain) = used.values()
    np.testing.assert_allclose(tips_soft, tips_plain, atol=1e-6)
    # measured: 48 instead of 115 on these three, 15 instead of 49 per pose over the first 12
    assert soft < 0.6 * plain, (soft, plain)


def test_a_soft_stage_that_stops_short_hands_its_iterate_on(four_finger_sim):
    sim = four_finger_sim.copy()
    a = np.full(10, 0.8)
    loads = sim._loads(None)
    x, work = sim._soft_start(sim.rest, a, loads, 3, 1000.0)      # 3 iterations: the stage fails
    assert work["stages"] == 0 and work["stopped_short"]
    k = sim.tendon_stiffness
    assert sim._energy(x, a, loads, k) < sim._energy(sim.rest, a, loads, k)
    assert sim.tendon_stiffness == four_finger_sim.tendon_stiffness


def test_a_cold_anthropomorphic_pose_whose_soft_stage_stalls_needs_no_load_continuation():
    # the 6th of seed 0's poses: its softened stage stalls near two tendons' kink and
    # stops at max_iter; starting again from rest then failed too, and load
    # continuation took 94 factorisations (3.0 s); from the stage's iterate, 43
    sim = foamlab.Simulator(foamlab.hands.anthropomorphic())
    a = np.random.default_rng(0).uniform(0, 1, (6, sim.hand.n_tendons))[5]
    res = sim.solve(a)
    assert res.converged and "continuation" not in res.message, res.message
    assert res.factorizations < 60


def test_node_jacobian_holds_the_fingertip_rows(four_finger_sim):
    sim = four_finger_sim
    res = sim.solve(np.full(10, 0.2))
    N = sim.node_jacobian(res)
    assert N.shape == (3 * sim.n_nodes, 10)
    tips = list(sim.hand.fingertips.values())
    rows = np.concatenate([(3 * idx[:, None] + np.arange(3)).ravel() for idx in tips[:1]])
    np.testing.assert_allclose(N[rows].reshape(len(tips[0]), 3, 10).mean(axis=0),
                               sim.fingertip_jacobian(res)[:3], rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="converged"):
        sim.node_jacobian(sim.solve(np.full(10, 0.4), max_iter=1, continuation=False))


def test_external_force_moves_the_fingertip(four_finger_sim):
    sim = four_finger_sim
    hand = sim.hand
    f = np.zeros((hand.n_nodes, 3))
    tip = hand.fingertips["finger2"]
    f[tip, 0] = 0.5 / tip.size               # 0.5 N sideways on finger 2's tip
    res = sim.solve(np.zeros(10), forces=f)
    base = sim.solve(np.zeros(10))
    assert res.converged
    assert res.fingertips[1, 0] - base.fingertips[1, 0] > 1e-4


def test_gravity_sags_a_horizontal_beam():
    nodes, tets = box_mesh((0.1, 0.01, 0.01), (20, 2, 2))
    hand = foamlab.Hand.from_arrays(nodes, tets, pins=np.nonzero(nodes[:, 0] < 1e-12)[0],
                                    fingertips={"tip": np.nonzero(np.isclose(nodes[:, 0], 0.1))[0]})
    soft = foamlab.Material(160.0, 3e4, 0.25)
    res = Simulator(hand, material=soft).solve(np.zeros(0))
    assert res.fingertips[0, 2] < hand.rest_fingertips()[0, 2] - 1e-4


def test_fingertip_jacobian_matches_finite_differences(four_finger_sim):
    sim = Simulator(four_finger_sim.hand, force_tol=1e-9)
    a = np.linspace(0.1, 0.3, 10)
    res = sim.solve(a)
    J = sim.fingertip_jacobian(res)
    assert J.shape == (12, 10)
    h = 1e-5
    for t in (0, 3, 8):
        ap, am = a.copy(), a.copy()
        ap[t] += h
        am[t] -= h
        fd = (sim.solve(ap, x0=res).fingertips - sim.solve(am, x0=res).fingertips).ravel() / (2 * h)
        np.testing.assert_allclose(J[:, t], fd, atol=2e-3 * np.abs(fd).max() + 1e-7)


def test_tension_jacobian_matches_finite_differences(four_finger_sim):
    sim = Simulator(four_finger_sim.hand, force_tol=1e-9)
    a = np.linspace(0.1, 0.3, 10)
    res = sim.solve(a)
    N = sim.node_jacobian(res)
    G = sim.tension_jacobian(res, N)
    np.testing.assert_array_equal(G, sim.tension_jacobian(res))
    np.testing.assert_array_equal(sim.fingertip_jacobian(res, N), sim.fingertip_jacobian(res))
    h = 1e-5
    for t in (0, 3, 8):
        ap, am = a.copy(), a.copy()
        ap[t] += h
        am[t] -= h
        fd = (sim.solve(ap, x0=res).tendon_tensions - sim.solve(am, x0=res).tendon_tensions) / (2 * h)
        np.testing.assert_allclose(G[:, t], fd, atol=2e-3 * np.abs(fd).max() + 1e-6)
    assert np.all(G[res.tendon_tensions == 0] == 0)     # a slack tendon's tension stays 0
    with pytest.raises(ValueError, match="node_jacobian must be"):
        sim.tension_jacobian(res, N[:, :3])


def test_slack_tendon_has_zero_sensitivity(finger):
    sim = Simulator(finger)
    res = sim.solve(np.array([0.3, 0.0]))   # the extensor is stretched ... or slack
    J = sim.fingertip_jacobian(res)
    if res.tendon_tensions[1] == 0:
        assert np.all(J[:, 1] == 0)
    assert np.abs(J[:, 0]).max() > 0


def test_unconverged_is_never_silent(four_finger_sim):
    res = four_finger_sim.solve(np.full(10, 0.4), max_iter=1)
    assert not res.converged and res.message
    with pytest.raises(SolverError, match="did not converge"):
        four_finger_sim.solve(np.full(10, 0.4), max_iter=1, strict=True)
    with pytest.raises(ValueError, match="converged"):
        four_finger_sim.fingertip_jacobian(res)


@pytest.mark.parametrize("a, word", [
    (np.full(9, 0.1), "got 9 numbers$"),
    (np.r_[np.full(9, 0.1), np.nan], "got NaN or infinity"),
    (np.r_[np.full(9, 0.1), 1.2], "has 1.2$"),
    (np.r_[np.full(9, 0.1), -0.1], "has -0.1$"),
    (np.zeros((2, 10)), r"got an array of shape \(2, 10\)$"),
])
def test_bad_activations(four_finger_sim, a, word):
    names = four_finger_sim.hand.tendon_names
    rule = rf"^activations must be 10 numbers in \[0, 1\], one per tendon \({', '.join(names)}\); .*"
    with pytest.raises(ValueError, match=rule + word):
        four_finger_sim.solve(a)


def test_activations_that_are_not_numbers_are_a_type_error(four_finger_sim):
    with pytest.raises(TypeError, match=r"activations must be 10 numbers in \[0, 1\].*: got str 'half'"):
        four_finger_sim.solve("half")


def test_bad_forces_and_starts(four_finger_sim):
    sim = four_finger_sim
    a = np.zeros(10)
    with pytest.raises(ValueError, match="forces"):
        sim.solve(a, forces=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        sim.solve(a, forces=np.full((sim.n_nodes, 3), np.nan))
    with pytest.raises(ValueError, match="x0"):
        sim.solve(a, x0=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="inverts"):
        sim.solve(a, x0=sim.rest * [1, 1, -1])
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="max_iter must be a whole number >= 1"):
            sim.solve(a, max_iter=bad)


@pytest.mark.parametrize("kwargs, word, error", [
    (dict(tendon_stiffness=-1), "tendon_stiffness", ValueError),
    (dict(pin_stiffness=0), "pin_stiffness", ValueError),
    (dict(gravity=(0, 9.81)), "gravity", ValueError),
    (dict(linear_solver="magic"), "linear_solver", ValueError),
    (dict(material="foam"), "Material", TypeError),
])
def test_bad_simulator_settings(finger, kwargs, word, error):
    with pytest.raises(error, match=word):
        Simulator(finger, **kwargs)


def test_stiffness_settings_are_reported(finger):
    sim = Simulator(finger, tendon_stiffness=2e4, pin_stiffness=5e5)
    assert (sim.tendon_stiffness, sim.pin_stiffness) == (2e4, 5e5)
    default = Simulator(finger)
    assert default.tendon_stiffness == foamlab.sim.simulator.DEFAULT_TENDON_STIFFNESS
    assert default.pin_stiffness == foamlab.sim.simulator.DEFAULT_PIN_STIFFNESS


def test_qdldl_backend_agrees(finger):
    a = np.array([0.3, 0.1])
    r1 = Simulator(finger).solve(a)
    r2 = Simulator(finger, linear_solver="qdldl").solve(a)
    np.testing.assert_allclose(r1.fingertips, r2.fingertips, atol=1e-7)


def test_tendon_energy_is_the_unilateral_spring(finger):
    sim = Simulator(finger, gravity=(0, 0, 0))
    x = sim.rest.copy()
    a = np.array([0.2, 0.0])
    # at rest the foam, pins and the slack extensor store nothing; the flexor stores
    # k/2 (l0 - l0 (1 - alpha))^2, alpha = 0.2 x max_contraction (activation -> contraction)
    alpha = 0.2 * finger.max_contraction[0]
    expected = 0.5 * sim.tendon_stiffness * (alpha * sim.rest_lengths[0]) ** 2
    assert sim.energy(x, a) == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(sim.tendon_tensions(x, a), [sim.tendon_stiffness * alpha * sim.rest_lengths[0], 0])
    np.testing.assert_allclose(sim.contracted_lengths(a), sim.rest_lengths * (1 - np.array([alpha, 0])))


def test_fast_kernels_match_the_reference_kernel(four_finger_sim):
    sim = four_finger_sim
    x = sim.solve(np.linspace(0, 0.4, 10)).x
    a = np.zeros(10)
    E_fast, g_fast, _ = sim._evaluate_hessian(x, a, sim._loads(None), sim.tendon_stiffness)
    fast = sim._data.copy()
    grad = np.zeros_like(x)
    data = sim._base_data.copy()
    E_ref = fem.elastic_gradient_hessian(x, sim._tets, sim._Dm_inv, sim._vol, sim._mu, sim._lam,
                                         grad, data, sim._elem_slots, True, False)
    e = foamlab.model.embedding.Embedding.from_node_paths(sim.hand.tendons)
    assert np.array_equal(e.nodes, sim._embedding.nodes)
    fem.tendon_terms(x, e.nodes, e.point_ptr, sim.rest_lengths, a, sim.tendon_stiffness,
                     grad, sim._tendon_hess, True, sim.max_tension)
    fem.scatter_add(sim._tendon_hess, sim._tendon_slots, data)
    d = x[sim._pins] - sim.rest[sim._pins]
    grad[sim._pins] += sim.pin_stiffness * d
    grad -= sim._loads(None)
    np.testing.assert_allclose(g_fast, grad, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(fast, data, rtol=1e-10, atol=1e-6)


def test_activation_one_is_the_tendons_maximum_contraction(finger):
    """Activations are normalised: a max_contraction = the contraction level, so two
    hands that differ only in max_contraction reach the same pose at the same level."""
    a = Simulator(finger.with_max_contraction(0.3)).solve(np.array([1.0, 0.0]))
    b = Simulator(finger.with_max_contraction(0.6)).solve(np.array([0.5, 0.0]))
    assert a.converged and b.converged
    np.testing.assert_allclose(a.x, b.x, atol=1e-9)
    np.testing.assert_allclose(a.tendon_lengths[0] / Simulator(finger).rest_lengths[0], 0.7, atol=0.05)
    with pytest.raises(ValueError, match="maximum contraction"):
        Simulator(finger).solve(np.array([1.2, 0.0]))


# ------------------------------------------------------------------ tendon force limit
def _one_tendon_terms(x, act, limit, want_hess=True):
    nodes, ptr = np.arange(3), np.array([0, 3])
    grad, hess = np.zeros_like(x), np.zeros(81)
    E, lengths = fem.tendon_terms(x, nodes, ptr, np.array([0.03]), np.array([act]), 1e5, grad, hess,
                                  want_hess, np.array([limit]))
    return E, grad, hess.reshape(9, 9), lengths[0]


@pytest.mark.parametrize("stretch_mm", [0.05, 0.1999, 0.2001, 0.5, 3.0])
def test_force_limited_tendon_derivatives_match_finite_differences(stretch_mm):
    """Either side of the join at k s = T_max (here T_max = 20 N, s* = 0.2 mm)."""
    base = np.array([[0.0, 0, 0], [0.01, 0.002, 0], [0.02, 0, 0.001]])
    length = _one_tendon_terms(base, 0.0, np.inf)[3]
    act = 1.0 - (length - stretch_mm * 1e-3) / 0.03           # l_c = l - stretch
    E, g, H, _ = _one_tendon_terms(base, act, 20.0)
    h = 1e-9
    for i, j in [(0, 0), (1, 1), (1, 2), (2, 0)]:
        xp, xm = base.copy(), base.copy()
        xp[i, j] += h
        xm[i, j] -= h
        assert (_one_tendon_terms(xp, act, 20.0)[0] - _one_tendon_terms(xm, act, 20.0)[0]) / (2 * h) \
            == pytest.approx(g[i, j], rel=1e-5, abs=1e-9)
        fd = (_one_tendon_terms(xp, act, 20.0)[1] - _one_tendon_terms(xm, act, 20.0)[1]).ravel() / (2 * h)
        np.testing.assert_allclose(H[3 * i + j], fd, rtol=1e-4, atol=1e-3 * np.abs(H).max())
    tension = np.linalg.norm(g[0])                   # the end node feels the full tension
    assert tension == pytest.approx(min(1e5 * stretch_mm * 1e-3, 20.0), rel=1e-9)


def test_force_limited_energy_is_c1_at_the_join():
    base = np.array([[0.0, 0, 0], [0.01, 0.002, 0], [0.02, 0, 0.001]])
    length = _one_tendon_terms(base, 0.0, np.inf)[3]
    s_star = 20.0 / 1e5
    act = lambda s: 1.0 - (length - s) / 0.03
    below = _one_tendon_terms(base, act(s_star * (1 - 1e-9)), 20.0)[0]
    above = _one_tendon_terms(base, act(s_star * (1 + 1e-9)), 20.0)[0]
    assert below == pytest.approx(0.5 * 1e5 * s_star ** 2, rel=1e-6) == pytest.approx(above, rel=1e-6)
    far = _one_tendon_terms(base, act(3 * s_star), 20.0)[0]
    assert far == pytest.approx(20.0 * (3 * s_star - s_star / 2), rel=1e-9)   # linear beyond


def test_tensions_never_exceed_the_limit_and_every_random_pose_converges(four_finger):
    limit = 15.0
    free = Simulator(four_finger)
    limited = Simulator(four_finger, max_tension=limit)
    rng = np.random.default_rng(3)
    capped = 0
    for _ in range(8):
        a = rng.uniform(0, 1, 10)
        res = limited.solve(a)
        assert res.converged, res.message
        assert res.tendon_tensions.max() <= limit * (1 + 1e-12)
        capped += int(free.solve(a).tendon_tensions.max() > limit)
    assert capped >= 4, "the limit should matter over this range"


def test_the_limit_comes_from_the_hand_and_travels_with_it(four_finger, tmp_path):
    hand = four_finger.with_max_tension({n: 10.0 + i for i, n in enumerate(four_finger.tendon_names)})
    assert hand.digest() != four_finger.digest()
    assert hand.differences(four_finger) == ["max_tension"]
    assert four_finger.with_max_tension(None).digest() == four_finger.digest()
    np.testing.assert_array_equal(Simulator(hand).max_tension, hand.max_tension)
    np.testing.assert_array_equal(Simulator(hand, max_tension=7.0).max_tension, np.full(10, 7.0))
    assert np.isinf(Simulator(four_finger).max_tension).all()
    hand.save(tmp_path / "limited")
    again = foamlab.Hand.load(tmp_path / "limited")
    np.testing.assert_array_equal(again.max_tension, hand.max_tension)
    assert again.digest() == hand.digest()


def test_a_tendon_at_its_limit_has_no_activation_sensitivity(finger):
    sim = Simulator(finger, max_tension=1.0)
    res = sim.solve(np.array([0.8, 0.0]))
    assert res.converged and res.tendon_tensions[0] == pytest.approx(1.0)
    assert np.abs(sim.node_jacobian(res)[:, 0]).max() == 0.0


@pytest.mark.parametrize("value, word", [(0.0, "positive"), (-1.0, "positive"), ([1.0, 2.0, 3.0], "one per tendon"),
                                         ({"flexor": 1.0}, "every tendon"), ("lots", "one per tendon")])
def test_bad_force_limits_are_refused(finger, value, word):
    with pytest.raises(ValueError, match=word):
        Simulator(finger, max_tension=value)


def test_one_solve_can_start_softer_than_the_simulators_setting(four_finger):
    hand = four_finger
    sim = foamlab.Simulator(hand)
    a = np.full(hand.n_tendons, 0.6)
    default = sim.solve(a)
    softer = sim.solve(a, soft_start_force=1.0)
    never = sim.solve(a, soft_start_force=math.inf)
    assert "soft start" in softer.message and "soft start" not in never.message
    assert softer.converged and never.converged and default.converged
    np.testing.assert_allclose(softer.x, never.x, atol=1e-6)           # the same equilibrium
    assert sim.soft_start_force == foamlab.sim.simulator.SOFT_START_FORCE    # the setting untouched
    for bad in (0.0, -1.0, "100", np.nan, True):
        with pytest.raises(ValueError, match="soft_start_force"):
            sim.solve(a, soft_start_force=bad)


def test_a_pickled_simulator_is_a_fresh_copy_with_the_same_settings(finger):
    import pickle

    sim = Simulator(finger, force_tol=2e-6, tendon_stiffness=3e4, max_tension=40.0)
    sim.line_refine, sim.soft_start_force = False, 50.0
    a = np.full(finger.n_tendons, 0.3)
    before = sim.solve(a)                   # holds a factorisation, which does not pickle
    twin = pickle.loads(pickle.dumps(sim))
    assert (twin.force_tol, twin.tendon_stiffness, twin.line_refine, twin.soft_start_force) == \
        (2e-6, 3e4, False, 50.0)
    assert np.array_equal(twin.max_tension, sim.max_tension)
    assert np.array_equal(twin.solve(a).x, sim.solve(a).x)          # a cold solve: the same bits
    assert np.array_equal(sim.solve(a).x, before.x)


# ------------------------------------------------- the simulator's public seams
def _patched_routing(hand):
    from foamlab.model.routing import DEFAULT_PATCH_RADIUS, Routing
    r = Routing.from_hand(hand)
    for name in r.names:
        r.set_tendon(name, patch_radius=DEFAULT_PATCH_RADIUS)
    return r


def test_a_routing_edit_through_with_hand_answers_as_a_fresh_simulator(four_finger):
    """The studio's fast path (with_hand on the old simulator, then its copy) against a
    simulator built from scratch from the same design (a routing read back from its
    dict: no cache shared), bit for bit."""
    from foamlab.model.routing import Routing
    routing = _patched_routing(four_finger)
    sim = Simulator(four_finger.with_routing(routing))
    name = routing.names[0]
    routing.move_via(name, 2, routing.positions(name)[2] + [0.0, 0.0, 0.003])
    fast = sim.with_hand(four_finger.with_routing(routing)).copy()
    assert fast._mesh is sim._mesh                      # the mesh's precomputation is shared ...
    assert fast._pattern is not sim._pattern            # ... and the moved patch is a new pattern
    cold = Routing.from_dict(routing.to_dict(), four_finger.nodes, four_finger.faces, four_finger.tets)
    fresh = Simulator(four_finger.with_routing(cold))
    for attr in ("indices", "indptr", "elem_slots", "tendon_slots", "diag_slots"):
        np.testing.assert_array_equal(getattr(fast._pattern, attr), getattr(fresh._pattern, attr))
    a = np.linspace(0.1, 0.6, four_finger.n_tendons)
    r_fast, r_fresh = fast.solve(a), fresh.solve(a)
    assert r_fast.converged
    np.testing.assert_array_equal(r_fast.x, r_fresh.x)
    np.testing.assert_array_equal(fast.node_jacobian(r_fast), fresh.node_jacobian(r_fresh))
    np.testing.assert_array_equal(fast.solve(a + 0.05, x0=r_fast).x, fresh.solve(a + 0.05, x0=r_fresh).x)


def test_the_merged_pattern_is_that_of_one_sort_over_every_entry(four_finger):
    from foamlab.sim.simulator import _block_indices
    sim = Simulator(four_finger.with_routing(_patched_routing(four_finger)))
    n_dof = 3 * sim.n_nodes
    blocks = [_block_indices(sim._tets)] + [
        _block_indices(sim._union_nodes[sim._union_ptr[t]:sim._union_ptr[t + 1]][None, :])
        for t in range(four_finger.n_tendons)] + [(np.arange(n_dof), np.arange(n_dof))]
    rows, cols = np.concatenate([r for r, _ in blocks]), np.concatenate([c for _, c in blocks])
    upper = rows <= cols
    uniq, inverse = np.unique(cols[upper] * n_dof + rows[upper], return_inverse=True)
    slots = np.full(rows.size, -1)
    slots[upper] = inverse.ravel()
    n_elem, pattern = sim._tets.shape[0] * 144, sim._pattern
    np.testing.assert_array_equal(pattern.indices, uniq % n_dof)
    np.testing.assert_array_equal(pattern.elem_slots, slots[:n_elem])
    np.testing.assert_array_equal(pattern.tendon_slots, slots[n_elem:n_elem + pattern.tendon_slots.size])
    np.testing.assert_array_equal(pattern.coo_rows, rows)


def test_with_hand_refuses_unknown_options_and_takes_the_new_hands_tendons(four_finger, finger):
    sim = Simulator(four_finger, force_tol=1e-6, max_tension=30.0)
    with pytest.raises(TypeError, match="unknown option"):
        sim.with_hand(four_finger, force_tolerance=1e-6)
    with pytest.raises(TypeError, match="foamlab.Hand"):
        sim.with_hand("four_finger")
    other = sim.with_hand(finger)                       # another mesh: computed afresh
    assert other._mesh is not sim._mesh and other.force_tol == 1e-6
    assert np.all(np.isinf(other.max_tension)) and other.hand.n_tendons == 2


def test_tendon_slack_lengthens_each_tendon_and_keeps_the_stroke(four_finger_sim):
    sim = four_finger_sim.copy()
    l0, m = sim.rest_lengths.copy(), sim.max_contraction.copy()
    a = np.full(10, 0.4)
    slack = np.linspace(-0.05, 0.1, 10)
    sim.set_tendon_slack(slack)
    np.testing.assert_allclose(sim.contracted_lengths(a), l0 * (1 + slack - a * m), rtol=1e-12)
    np.testing.assert_array_equal(sim.rest_lengths, l0 * (1.0 + slack))       # what a fit used to write
    np.testing.assert_array_equal(sim.max_contraction, m / (1.0 + slack))
    np.testing.assert_array_equal(sim.copy().tendon_slack, slack)              # copies keep it
    twin = Simulator(four_finger_sim.hand, tendon_slack=slack)
    np.testing.assert_array_equal(twin.solve(a).x, sim.solve(a).x)
    sim.set_tendon_slack({"finger1_flexor": 0.2})
    assert sim.tendon_slack[0] == 0.2 and not sim.tendon_slack[1:].any()
    sim.set_tendon_slack(None)
    np.testing.assert_array_equal(sim.rest_lengths, l0)
    with pytest.raises(AttributeError):
        sim.rest_lengths = l0                           # through set_tendon_slack only


@pytest.mark.parametrize("slack, error, match", [
    (np.zeros(3), ValueError, "one value per tendon"),
    (np.full(10, -1.0), ValueError, "above -1"),
    (np.full(10, np.nan), ValueError, "finite"),
    ({"thumb": 0.1}, ValueError, "unknown tendon"),
    ({"finger1_flexor": "a lot"}, TypeError, "must be a number"),
    ("0.1", TypeError, "tendon_slack must be a number"),
])
def test_bad_tendon_slack_is_refused(four_finger_sim, slack, error, match):
    with pytest.raises(error, match=match):
        four_finger_sim.copy().set_tendon_slack(slack)


def test_factor_at_serves_sensitivity_solves_until_the_next_factorisation(four_finger_sim):
    sim = four_finger_sim.copy()
    res = sim.solve(np.full(10, 0.3))
    H = sim.factor_at(res)
    N = sim.node_jacobian(res, factor=H)
    np.testing.assert_array_equal(N, sim.copy().node_jacobian(res))
    rhs = np.random.default_rng(0).normal(size=(3 * sim.n_nodes, 2))
    np.testing.assert_allclose(sim.hessian(res.x, res.activations) @ H.solve(rhs), rhs, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        H.solve(np.ones(5))
    with pytest.raises(ValueError, match="factor_at"):
        sim.node_jacobian(sim.solve(np.full(10, 0.2)), factor=H)      # another result's factor
    assert not H.current
    with pytest.raises(ValueError, match="refactored"):
        H.solve(rhs)
    with pytest.raises(ValueError, match="converged"):
        sim.factor_at(sim.solve(np.full(10, 0.9), max_iter=1, continuation=False))


def test_reuse_factor_false_starts_as_a_new_simulator_would(four_finger_sim):
    sim = four_finger_sim.copy()
    first = sim.solve(np.full(10, 0.3))
    guess = first.x + 2e-4
    a = np.full(10, 0.35)
    mine = sim.solve(a, x0=guess, reuse_factor=False)
    np.testing.assert_array_equal(mine.x, sim.copy().solve(a, x0=guess).x)
    with pytest.raises(TypeError, match="reuse_factor"):
        sim.solve(a, reuse_factor="no")
