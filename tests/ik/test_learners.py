"""IK learners on a small hand (fast to simulate): API, accuracy ordering, refinement."""
import numpy as np
import pytest

import foamlab
from foamlab.ik import learners
from foamlab.ik.datasets import generate

from conftest import make_finger


@pytest.fixture(scope="module")
def finger_data(finger):
    train = generate(finger, 300, seed=0, progress=False)     # contractions up to 50 %
    test = generate(finger, 20, seed=1, progress=False)
    assert train.converged.all() and test.converged.all()
    return finger, train, test


def _resimulated_error(sim, activations, targets):
    """Mean fingertip distance (m) after simulating the predicted activations."""
    return np.mean([np.linalg.norm(sim.solve(a).fingertips.ravel() - t)
                    for a, t in zip(activations, targets)])


@pytest.mark.parametrize("make", [learners.NearestNeighbor, learners.Ridge, learners.LocalLinear,
                                  lambda: learners.MLP(epochs=5)])
def test_learners_share_the_estimator_api(finger_data, make):
    hand, train, test = finger_data
    model = make()
    assert model.fit(train.fingertips, train.activations) is model
    pred = model.predict(test.fingertips)
    assert pred.shape == test.activations.shape
    assert pred.min() >= 0.0 and pred.max() <= 1.0            # clipped to the range
    with pytest.raises(ValueError, match="coordinates"):
        model.predict(np.hstack([test.fingertips, test.fingertips]))   # two fingertips, not one


@pytest.mark.parametrize("make", [learners.NearestNeighbor, learners.Ridge, learners.MLP, learners.LocalLinear,
                                  lambda: learners.SimulationRefined(foamlab.Simulator(make_finger())),
                                  lambda: learners.DDPGHER(foamlab.Simulator(make_finger()))])
def test_predicting_before_fit_is_scikit_learns_not_fitted_error(make):
    from sklearn.exceptions import NotFittedError
    from sklearn.utils.validation import check_is_fitted

    learner = make()
    with pytest.raises(NotFittedError, match=f"{type(learner).__name__} is not fitted yet: call fit"):
        learner.predict(np.zeros((1, 3)))
    with pytest.raises(NotFittedError):            # and scikit-learn's own check agrees
        check_is_fitted(learner)


def test_unfitted_and_bad_input_errors():
    with pytest.raises(ValueError, match="not fitted"):
        learners.NearestNeighbor().predict(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="3 n_fingers"):
        learners.Ridge().fit(np.zeros((4, 4)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="rows"):
        learners.Ridge().fit(np.zeros((4, 3)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="NaN"):
        learners.LocalLinear().fit(np.full((4, 3), np.nan), np.zeros((4, 2)))
    X, Y = np.random.default_rng(0).random((8, 3)), np.random.default_rng(1).random((8, 2))
    with pytest.raises(ValueError, match="k must be a whole number >= 1"):
        learners.LocalLinear(k=0).fit(X, Y)
    with pytest.raises(ValueError, match="ridge must be a number >= 0"):
        learners.LocalLinear(ridge=-1.0).fit(X, Y)
    with pytest.raises(ValueError, match="alphas must be regularisation strengths > 0"):
        learners.Ridge(alphas=-1.0).fit(X, Y)
    with pytest.raises(TypeError, match="must be a foamlab.Simulator, got NoneType"):
        learners.SimulationRefined(None).fit(X, Y)


def test_nearest_neighbour_returns_training_activations(finger_data):
    _, train, _ = finger_data
    nn = learners.NearestNeighbor().fit(train.fingertips, train.activations)
    np.testing.assert_array_equal(nn.predict(train.fingertips[:5]), train.activations[:5])


def test_local_linear_beats_nearest_neighbour_and_refinement_beats_both(finger_data):
    hand, train, test = finger_data
    sim = foamlab.Simulator(hand)
    err = {}
    for name, model in [("nn", learners.NearestNeighbor()), ("ll", learners.LocalLinear(k=12))]:
        model.fit(train.fingertips, train.activations)
        err[name] = _resimulated_error(sim, model.predict(test.fingertips), test.fingertips)
    refined = learners.SimulationRefined(sim, base=learners.NearestNeighbor(), tol=1e-5)
    refined.fit(train.fingertips, train.activations)
    pred = refined.predict(test.fingertips)
    err["refined"] = _resimulated_error(sim, pred, test.fingertips)
    assert err["ll"] < 0.5 * err["nn"]
    assert err["refined"] < 1e-4 and err["refined"] < 0.1 * err["ll"]     # below 0.1 mm
    np.testing.assert_allclose(refined.last_errors_.mean(), err["refined"], rtol=1e-3, atol=1e-8)


def _record_solves_from_rest(sim):
    """A list that gets (soft-start threshold, message) of every solve from rest."""
    from_rest = []
    solve = sim.solve

    def recording_solve(a, x0=None, **kw):
        res = solve(a, x0=x0, **kw)
        if x0 is None:
            from_rest.append((kw.get("soft_start_force") or sim.soft_start_force, res.message))
        return res

    sim.solve = recording_solve
    return from_rest


def test_refinement_warm_starts_each_query_from_the_poses_it_has_solved(finger_data):
    hand, train, test = finger_data
    sim = foamlab.Simulator(hand)
    from_rest = _record_solves_from_rest(sim)
    refined = learners.SimulationRefined(sim, warm_start=True).fit(train.fingertips, train.activations)
    from_rest.clear()                                   # fit solved one pose for the tendon groups
    refined.predict(test.fingertips[:1])
    assert len(from_rest) == 1 and refined.reservoir_.count >= 2
    refined.predict(test.fingertips[1:6])
    assert len(from_rest) == 1                          # later queries start from kept poses
    assert refined.last_errors_.max() < 1e-4
    for cold in (learners.SimulationRefined(sim, warm_start=False), learners.SimulationRefined(sim)):
        cold.fit(train.fingertips, train.activations)
        from_rest.clear()
        cold.predict(test.fingertips[1:3])
        assert len(from_rest) == 2 and cold.reservoir_ is None      # cold is the default


def test_the_first_solve_is_softened_more_than_the_simulators_default(finger_data):
    hand, train, test = finger_data
    sim = foamlab.Simulator(hand)
    messages = _record_solves_from_rest(sim)
    for force, stages in [(100.0, "2 stages"), (None, "1 stage ")]:
        messages.clear()
        refined = learners.SimulationRefined(sim, base=learners.NearestNeighbor(), soft_start_force=force)
        refined.fit(train.fingertips, train.activations).predict(test.fingertips[:1])
        (used, message), = messages
        assert used == (force or foamlab.sim.simulator.SOFT_START_FORCE) and stages in message + " "
        assert refined.last_errors_[0] < 1e-4
    assert sim.soft_start_force == foamlab.sim.simulator.SOFT_START_FORCE        # given back after the solve
    for bad in (0.0, -5.0):
        with pytest.raises(ValueError, match="soft_start_force"):
            learners.SimulationRefined(sim, soft_start_force=bad).fit(train.fingertips, train.activations)
    with pytest.raises(ValueError, match="damping_floor"):
        learners.SimulationRefined(sim, damping_floor=np.nan).fit(train.fingertips, train.activations)


def test_seed_poses_solve_training_poses_into_the_reservoir_at_fit(finger_data):
    hand, train, test = finger_data
    sim = foamlab.Simulator(hand)
    seeded = learners.SimulationRefined(sim, seed_poses=12, seed=3).fit(train.fingertips, train.activations)
    assert seeded.n_seeded_ == 12 and seeded.reservoir_.count == 12
    kept = seeded.reservoir_.keys[:12]
    picked = [np.flatnonzero(np.all(train.activations == k, axis=1)) for k in kept]
    assert all(len(p) == 1 for p in picked) and len({int(p[0]) for p in picked}) == 12
    again = learners.SimulationRefined(sim, seed_poses=12, seed=3).fit(train.fingertips, train.activations)
    np.testing.assert_array_equal(np.sort(again.reservoir_.keys[:12], axis=0), np.sort(kept, axis=0))
    other = learners.SimulationRefined(sim, seed_poses=12, seed=4).fit(train.fingertips, train.activations)
    assert not np.array_equal(np.sort(other.reservoir_.keys[:12], axis=0), np.sort(kept, axis=0))
    seeded.predict(test.fingertips[:2])
    assert seeded.last_errors_.max() < 1e-4
    assert learners.SimulationRefined(sim).fit(train.fingertips, train.activations).n_seeded_ == 0
    for bad, word in [(-1, "whole number"), (2.5, "whole number")]:
        with pytest.raises(ValueError, match=word):
            learners.SimulationRefined(sim, seed_poses=bad).fit(train.fingertips, train.activations)
    with pytest.raises(ValueError, match="exceeds the 20 poses"):
        learners.SimulationRefined(sim, seed_poses=50, reservoir_size=20).fit(train.fingertips, train.activations)
    with pytest.raises(ValueError, match="warm_start=True"):
        learners.SimulationRefined(sim, seed_poses=5, warm_start=False).fit(train.fingertips, train.activations)


def test_refinement_stops_when_it_stalls(finger_data):
    hand, train, test = finger_data
    sim = foamlab.Simulator(hand)
    jacobians = []
    jacobian = sim.node_jacobian
    sim.node_jacobian = lambda res: jacobians.append(1) or jacobian(res)
    refined = learners.SimulationRefined(sim, base=learners.NearestNeighbor(), tol=1e-12)
    refined.fit(train.fingertips, train.activations)
    refined.FLAT_GAIN = 0.0                                 # never flat: runs to max_iter or no progress
    refined.predict(test.fingertips[:1])
    patient = len(jacobians)
    jacobians.clear()
    refined.FLAT_GAIN = 0.999                               # every step flat: two steps, then stop
    refined.predict(test.fingertips[:1])
    assert len(jacobians) == 2 < patient


def test_a_refinement_step_at_a_bound_still_moves_the_other_activations():
    refined = learners.SimulationRefined(simulator=None)         # the step needs no simulator
    J = np.array([[1.0, 1.0], [0.0, 0.2]])
    r = np.array([-1.0, 0.0])                           # wants s0 + s1 = 1, s1 small
    a = np.array([0.95, 0.2])                           # s0 can only go up by 0.05
    step = refined._step(J, r, a, lam=1e-9)
    assert np.all(a + step <= 1.0 + 1e-12) and np.all(a + step >= -1e-12)
    free = -np.linalg.solve(J.T @ J + 1e-9 * np.diag(np.diag(J.T @ J)), J.T @ r)
    clipped = np.clip(a + free, 0.0, 1.0) - a
    assert np.linalg.norm(J @ step + r) < 0.5 * np.linalg.norm(J @ clipped + r)


def test_a_step_that_would_slacken_a_taut_tendon_stops_where_its_tension_reaches_zero():
    refined = learners.SimulationRefined(simulator=None)
    J = np.array([[1.0, 0.5], [0.0, 1.0]])
    r = np.array([0.0, 0.2])                            # wants s1 = -0.2: tendon 1 eased off
    a = np.array([0.5, 0.5])
    tensions = np.array([3.0, 2.0])                     # N
    G = np.array([[40.0, 5.0], [5.0, 20.0]])            # tendon 1 goes slack at s1 of about -0.1
    free = refined._step(J, r, a, lam=1e-9)
    held = refined._step(J, r, a, lam=1e-9, tensions=tensions, G=G)
    assert (tensions + G @ free)[1] < -1.0              # the linear model alone sends it slack
    np.testing.assert_allclose((tensions + G @ held)[1], 0.0, atol=0.01)
    assert (tensions + G @ held)[0] > 0                 # the other tendon stays taut
    np.testing.assert_allclose(refined._step(J, r, a, 1e-9, tensions, np.zeros((2, 2))), free)


def test_the_damping_floor_keeps_a_weak_tendon_from_crossing_its_range():
    J = np.array([[1.0, 1e-4], [0.0, 1e-4]])            # tendon 1 barely moves the fingertips
    r = np.array([-0.01, -0.001])
    a = np.array([0.5, 0.5])
    floored = learners.SimulationRefined(simulator=None)._step(J, r, a, lam=1e-3)
    marquardt = learners.SimulationRefined(simulator=None, damping_floor=0.0)._step(J, r, a, lam=1e-3)
    assert abs(marquardt[1]) > 0.4                      # to its bound, for a micrometre
    assert abs(floored[1]) < 0.05
    assert abs(floored[0] - 0.01) < 1e-3                # the strong tendon still does the work


def test_mlp_training_lowers_its_loss(finger_data):
    _, train, _ = finger_data
    mlp = learners.MLP(epochs=8, seed=1).fit(train.fingertips, train.activations)
    assert mlp.loss_curve_[-1] < mlp.loss_curve_[0]
    again = learners.MLP(epochs=8, seed=1).fit(train.fingertips, train.activations)
    np.testing.assert_allclose(again.predict(train.fingertips[:3]), mlp.predict(train.fingertips[:3]))


def test_goal_environment_follows_the_gymnasium_api(finger):
    from gymnasium.utils.env_checker import check_env

    from foamlab.ik.rl import FoamHandGoalEnv

    env = FoamHandGoalEnv(foamlab.Simulator(finger), max_steps=3, seed=0)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    # the reward is minus the mean fingertip distance in cm, and vectorised for HER
    goals = np.stack([obs["achieved_goal"], obs["achieved_goal"] + [0.01, 0, 0]])
    np.testing.assert_allclose(env.compute_reward(goals, np.stack([obs["achieved_goal"]] * 2), {}),
                               [0.0, -1.0], atol=1e-5)
    calls = env.n_simulations
    env.step(env.action_space.sample())
    assert env.n_simulations == calls + 1


def test_the_environment_is_registered_with_gymnasium_and_reports_success(finger):
    import gymnasium

    from foamlab.ik.rl import ENV_ID, FoamHandGoalEnv

    assert ENV_ID == "foamlab/FoamHandGoal-v0" and ENV_ID in gymnasium.registry
    env = gymnasium.make(ENV_ID, simulator=foamlab.Simulator(finger), max_steps=3, seed=0, success_cm=0.5)
    assert isinstance(env.unwrapped, FoamHandGoalEnv) and env.unwrapped.max_steps == 3
    env.reset(seed=0)
    rest = env.unwrapped.sim.hand.rest_fingertips()
    env.unwrapped.set_goal(rest)
    _, reward, _, _, info = env.step(np.zeros(2, np.float32))          # staying at rest reaches it
    assert info["is_success"] is True and -reward <= 0.5
    env.unwrapped.set_goal(rest + [0.0, 0.0, 0.02])                    # 2 cm above: not reached at rest
    _, reward, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["is_success"] is False and -reward > 0.5
    with pytest.raises(TypeError, match="success_cm must be a number"):
        FoamHandGoalEnv(foamlab.Simulator(finger), success_cm="5 mm")
    with pytest.raises(ValueError, match="success_cm must be a distance"):
        FoamHandGoalEnv(foamlab.Simulator(finger), success_cm=-1.0)


def test_ddpg_her_trains_and_predicts(finger_data):
    hand, train, test = finger_data
    model = learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=120, learning_starts=40,
                             batch_size=32)
    model.fit(train.fingertips, train.activations)
    assert model.n_simulations_ >= 120              # simulator calls are its samples
    pred = model.predict(test.fingertips[:3])
    assert pred.shape == (3, hand.n_tendons) and pred.min() >= 0 and pred.max() <= 1
    activations, fingertips = model.rollout(test.fingertips[1])       # the episode predict plays
    assert activations.shape == (6, hand.n_tendons) and fingertips.shape == (6, 3)
    # the same policy and target; solves warm-started from other kept poses agree to tolerance
    np.testing.assert_allclose(activations[-1], pred[1], rtol=0, atol=1e-6)
    assert not activations[0].any()
    np.testing.assert_allclose(fingertips[0], foamlab.Simulator(hand).solve(activations[0]).fingertips.ravel(),
                               atol=1e-9)
    with pytest.raises(ValueError, match="one target"):
        model.rollout(test.fingertips[:2])
    with pytest.raises(ValueError, match="simulator"):
        learners.DDPGHER().fit(train.fingertips, train.activations)


def test_ddpg_her_checkpoint_is_the_run_of_that_length(finger_data):
    """One run scored at checkpoints gives the curve of separate runs: the policy at
    step 60 of a 120-step run (scored there, on another simulator) equals the policy
    a 60-step run ends with. Fails if scoring touched training (its env or solver
    state) or if continued learn() calls were not one run."""
    import torch

    hand, train, test = finger_data
    kw = dict(learning_starts=20, batch_size=16, seed=3)
    short = learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=60, **kw)
    short.fit(train.fingertips, train.activations)
    judge = foamlab.Simulator(hand)
    seen = {}

    def score(steps, model):
        seen[steps] = ({k: v.clone() for k, v in model.model_.actor.state_dict().items()},
                       model.n_simulations_)
        for a in model.predict(test.fingertips[:3]):             # rolls out, solves, as scoring does
            judge.solve(a)

    long = learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=120, checkpoints=(60,), **kw)
    long.fit(train.fingertips, train.activations, on_checkpoint=score)
    assert sorted(seen) == [60, 120]
    params, calls = seen[60]
    assert calls == short.n_simulations_ and seen[120][1] > calls
    for k, v in short.model_.actor.state_dict().items():
        assert torch.equal(v, params[k]), k
    assert not all(torch.equal(v, seen[120][0][k]) for k, v in params.items())
    with pytest.raises(ValueError, match="checkpoints"):
        learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=50, checkpoints=(80,)).fit(
            train.fingertips, train.activations)


def test_ddpg_her_continues_a_saved_run_weight_for_weight(finger_data, tmp_path):
    """A fit stopped after its first checkpoint and continued by a new learner (new
    simulator, same save folder) ends where one uninterrupted fit ends, weight for
    weight, whether the stop falls before learning starts or mid-episode (episodes
    are 5 steps). Fails if any part of the state (networks, optimisers, replay buffer,
    environment, random generators) were not carried over."""
    import torch

    hand, train, test = finger_data
    kw = dict(learning_starts=20, batch_size=16, seed=3)
    fit = lambda model: model.fit(train.fingertips, train.activations)
    for cut in (12, 33):
        whole = fit(learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=60, checkpoints=(cut,), **kw))
        folder = tmp_path / f"cut{cut}"
        first = fit(learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=cut, save_dir=folder, **kw))
        assert first.resumed_from_ == 0 and (folder / f"step-{cut:09d}" / "state.pkl").exists()
        rest = fit(learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=60, save_dir=folder, **kw))
        assert rest.resumed_from_ == cut and rest.model_.num_timesteps == 60
        assert rest.n_simulations_ == whole.n_simulations_
        for net in ("actor", "critic", "actor_target", "critic_target"):
            ours = getattr(rest.model_, net).state_dict()
            for k, v in getattr(whole.model_, net).state_dict().items():
                assert torch.equal(v, ours[k]), (cut, net, k)
        assert sorted(p.name for p in folder.iterdir()) == ["step-000000060"]   # the latest kept
    with pytest.raises(ValueError, match="another run"):
        fit(learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=90, save_dir=folder, **{**kw, "seed": 4}))


def test_a_saved_ddpg_her_policy_predicts_as_the_trained_learner(finger_data, tmp_path):
    """A policy file (the actor alone) loaded on a new simulator acts as the learner
    that saved it; files of another hand, other physics or of no policy are refused."""
    import torch

    hand, train, test = finger_data
    model = learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=40, learning_starts=20,
                             batch_size=16, seed=5).fit(train.fingertips, train.activations)
    path = model.save_policy(tmp_path / "policy.npz", fit_s=12.5)
    assert path.stat().st_size < 1e6
    again = learners.DDPGHER.load_policy(path, foamlab.Simulator(hand))
    assert (again.steps_, again.n_simulations_, again.notes_) == (40, model.n_simulations_, {"fit_s": 12.5})
    assert again.get_params()["seed"] == 5 and again.run_key_ == model.run_key_
    for k, v in model.model_.actor.state_dict().items():
        assert torch.equal(v, again.model_.actor.state_dict()[k]), k
    np.testing.assert_allclose(again.predict(test.fingertips[:4]), model.predict(test.fingertips[:4]),
                               rtol=0, atol=1e-9)
    other = make_finger(size=(0.016, 0.016, 0.07))
    with pytest.raises(ValueError, match="another hand"):
        learners.DDPGHER.load_policy(path, foamlab.Simulator(other))
    with pytest.raises(ValueError, match="other physics"):
        learners.DDPGHER.load_policy(path, foamlab.Simulator(hand, force_tol=1e-3))
    np.savez(tmp_path / "weights.npz", w=np.zeros(3))
    with pytest.raises(ValueError, match="not a DDPG"):
        learners.DDPGHER.load_policy(tmp_path / "weights.npz", foamlab.Simulator(hand))
    with pytest.raises(FileNotFoundError, match="no DDPG"):
        learners.DDPGHER.load_policy(tmp_path / "none.npz", foamlab.Simulator(hand))
    with pytest.raises(ValueError, match="not fitted"):
        learners.DDPGHER(foamlab.Simulator(hand)).save_policy(tmp_path / "unfitted.npz")


def test_mlps_trained_jointly_match_mlps_trained_alone():
    rng = np.random.default_rng(0)
    X, Y = rng.random((60, 6)), rng.random((60, 3))
    joint = learners.fit_mlps(X, Y, seeds=[3, 4], epochs=4)
    for m in joint:
        alone = learners.MLP(epochs=4, seed=m.seed).fit(X, Y)
        assert np.allclose(m.predict(X), alone.predict(X), atol=1e-5)
    assert not np.allclose(joint[0].predict(X), joint[1].predict(X), atol=1e-3)
    with pytest.raises(ValueError, match="epochs"):
        learners.MLP(epochs=0).fit(X, Y)


def test_the_batched_adam_update_is_the_per_tensor_one_bit_for_bit(monkeypatch):
    import torch

    rng = np.random.default_rng(1)
    X, Y = rng.random((80, 6)), rng.random((80, 3))
    fast = learners.fit_mlps(X, Y, seeds=[0, 1], epochs=3)
    adam = torch.optim.Adam
    monkeypatch.setattr(torch.optim, "Adam", lambda params, **kw: adam(params, **{**kw, "foreach": False}))
    loop = learners.fit_mlps(X, Y, seeds=[0, 1], epochs=3)
    for a, b in zip(fast, loop):
        np.testing.assert_array_equal(a.predict(X), b.predict(X))


@pytest.mark.parametrize("make", [learners.NearestNeighbor, learners.Ridge, learners.LocalLinear,
                                  lambda: learners.MLP(epochs=2)])
def test_a_one_tendon_hand_gets_one_column(make):
    """scikit-learn drops the axis of a single output; predictions stay (n, n_tendons)."""
    X = np.random.default_rng(0).normal(size=(40, 3)) * 0.01
    Y = np.clip(X @ [[5.0], [10.0], [0.0]] + 0.5, 0, 1)
    assert make().fit(X, Y).predict(X[:4]).shape == (4, 1)


def test_goal_units_and_absolute_actions(finger):
    """The setups of the ordering experiment: goals in cm from rest give the same
    rewards as goals in metres, and an absolute action sets the activations outright."""
    from gymnasium.utils.env_checker import check_env

    from foamlab.ik.rl import FoamHandGoalEnv

    sim = foamlab.Simulator(finger)
    metres = FoamHandGoalEnv(sim, max_steps=2, seed=0)
    cm = FoamHandGoalEnv(sim.copy(), max_steps=2, seed=0, goal_units="cm_from_rest", action="absolute")
    check_env(cm, skip_render_check=True)
    goal = sim.solve(np.full(finger.n_tendons, 0.6)).fingertips.ravel()
    obs_m, obs_c = metres.set_goal(goal), cm.set_goal(goal)
    rest = finger.rest_fingertips().ravel()
    np.testing.assert_allclose(obs_c["desired_goal"], (goal - rest) * 100, atol=1e-4)
    assert np.abs(obs_c["achieved_goal"]).max() < 1e-3           # rest is the origin
    r_m = metres.compute_reward(obs_m["achieved_goal"], obs_m["desired_goal"], {})
    r_c = cm.compute_reward(obs_c["achieved_goal"], obs_c["desired_goal"], {})
    assert r_m < -0.1 and r_c == pytest.approx(r_m, rel=1e-4)
    cm.step(np.full(finger.n_tendons, 0.2))                      # -> 0.6 of [0, 1]
    np.testing.assert_allclose(cm._a, 0.6)
    _, reward, *_ = cm.step(np.full(finger.n_tendons, 0.2))      # the same again: at the goal
    assert reward > -0.01
    with pytest.raises(ValueError, match="goal_units"):
        FoamHandGoalEnv(sim, goal_units="mm")
    with pytest.raises(ValueError, match="action"):
        FoamHandGoalEnv(sim, action="relative")


def test_ddpg_her_setup_options_reach_the_policy(finger_data):
    hand, train, _ = finger_data
    model = learners.DDPGHER(foamlab.Simulator(hand), total_timesteps=30, learning_starts=10,
                             batch_size=8, net_arch=(16, 8), goal_units="cm_from_rest")
    model.fit(train.fingertips, train.activations)
    sizes = [m.out_features for m in model.model_.actor.modules() if hasattr(m, "out_features")]
    assert sizes == [16, 8, hand.n_tendons]
    assert model.env_.goal_units == "cm_from_rest"
    # the saved-run key names only the options that differ from the defaults
    assert "net_arch" in model._run_key(train.fingertips)["params"]
    assert "action" not in model._run_key(train.fingertips)["params"]


def test_refining_in_two_processes_gives_the_same_bits(finger_data):
    hand, train, test = finger_data
    sim = foamlab.Simulator(hand)
    refined = learners.SimulationRefined(sim).fit(train.fingertips, train.activations)
    targets = test.fingertips[:4]
    serial = refined.predict(targets)
    serial_errors = refined.last_errors_.copy()
    refined.set_params(n_jobs=2)
    assert np.array_equal(refined.predict(targets), serial)
    assert np.array_equal(refined.last_errors_, serial_errors)
    assert refined.n_jobs == 2                      # predict leaves the parameter as it was


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "2"])
def test_a_bad_n_jobs_is_refused_before_fitting(finger_data, bad):
    hand, train, _ = finger_data
    refined = learners.SimulationRefined(foamlab.Simulator(hand), n_jobs=bad)
    with pytest.raises(ValueError, match="n_jobs must be"):
        refined.fit(train.fingertips, train.activations)
    assert not hasattr(refined, "base_")
