"""The visibility safety filter (safety/filter.py): discrete-time safety along whole episodes,
the continuous-time condition's violation, agreement with a real QP solver and between the
batched filter and the per-env shield, ground-truth ablation and degenerate input."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import visform_env
from visform.baselines.nominal import NominalController
from visform.baselines.registry import resolve_policy
from visform.baselines.rollout import episode_metrics, rollout
from visform.safety.filter import FilterResult, SafetyFilter, filter_result, shield_active
from visform.safety.filter_kernels import (
    RECOVERY_BACK_SPEED,
    rate_box_point,
    second_difference_point,
)
from visform.safety.qp import FEASIBLE_STATUSES, QPStatus
from visform.safety.shield import BatchedSafetyShield, SafetyShield
from visform_env.batched import BatchedFormationEnv
from visform_env.camera import MIN_DEPTH
from visform_env.core import SLOT_FEATURES, FormationCore
from visform_env.scenario import load_scenario

SEEDS = [0, 1, 2]
NOISE = {
    "clean": {},
    "pixel_std_0.5": {"pixel_std": 0.5},
    "pixel_std_1_rounded": {"pixel_std": 1.0, "round_pixels": True},
    "dropout_0.1": {"dropout": 0.1},
}


def nominal_factory(env):
    return NominalController.for_env(env)


def unsafe_after_optimal(rec) -> list[tuple[int, int, int, int, float]]:
    """(copy, step, follower, slot, h) wherever the true h after a step is < 0 although the
    follower's QP at that step was feasible (OPTIMAL, or COASTING / LOST: the QP of the rows
    there were was feasible); also any h < 0 at the start."""
    out = []
    mask = rec.slot_mask
    for b in range(rec.num_envs):
        n = int(rec.length[b])
        h = rec.barrier[: n + 1, b]
        for fi, s in zip(*np.nonzero(mask), strict=True):
            if h[0, fi, s] < 0:
                out.append((b, -1, fi, s, h[0, fi, s]))
            ok = np.isin(rec.status[:n, b, fi], FEASIBLE_STATUSES)
            bad = np.flatnonzero(ok & (h[1:, fi, s] < 0))
            out += [(b, int(k), fi, s, float(h[k + 1, fi, s])) for k in bad]
    return out


def optimal_fraction(rec) -> float:
    """The least fraction of follower-steps over the copies whose QP was feasible."""
    fr = [
        np.mean(np.isin(rec.status[: int(rec.length[b]), b], FEASIBLE_STATUSES))
        for b in range(rec.num_envs)
    ]
    return float(np.min(fr))


# --------------------------------------------------------------------------- the headline


@pytest.mark.parametrize("noise", list(NOISE))
@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle"])
def test_shield_keeps_true_barrier_nonnegative_every_step(scenario, noise):
    """The discrete-time remedy: h >= 0 at every step of the episode, for every leader,
    whenever the QP was OPTIMAL, not approximately."""
    cfg = load_scenario(scenario, noise=NOISE[noise])
    # a noise-free camera makes every seed the same episode: one is enough
    rec = rollout(cfg, nominal_factory, SEEDS if NOISE[noise] else [0], shield=True)
    assert rec.shielded
    assert (rec.length == cfg.episode.steps).all()  # whole episodes
    assert unsafe_after_optimal(rec) == []
    # non-vacuous: the QPs were (almost) all optimal and the shield did act
    assert optimal_fraction(rec) > 0.98
    assert (rec.delta > 1e-6).any()


@pytest.mark.parametrize("scenario", ["paper_single", "paper_triangle"])
def test_nominal_alone_loses_the_leader(scenario):
    """Without the shield the same controller violates: the test above is not vacuous."""
    rec = rollout(load_scenario(scenario), nominal_factory, [0], shield=False)
    m = episode_metrics(rec)
    assert m["min_barrier"] < 0 and m["violation_fraction"] > 0.05
    assert m["shield_interventions"] == 0


def test_continuous_condition_violates_on_the_triangle():
    """Eq. (13) as written, held over dt = 0.05 s, lets h fall below zero although every QP
    was feasible: why visform.safety.filter defaults to the discrete condition."""
    cfg = load_scenario("paper_triangle")
    rec = rollout(cfg, nominal_factory, [0], shield={"condition": "continuous", "margin": 0.0})
    bad = unsafe_after_optimal(rec)
    assert bad, "expected h < 0 after an OPTIMAL continuous-time QP"
    assert episode_metrics(rec)["min_barrier"] < 0


def test_shield_through_the_pettingzoo_wrapper_is_safe():
    env = SafetyShield(visform_env.parallel_env("paper_triangle", noise={"pixel_std": 0.5}))
    obs, infos = env.reset(seed=1)
    pol = NominalController.for_env(env)
    for a in env.agents:
        assert np.all(infos[a]["barrier"] >= 0)
    steps = optimal = 0
    while env.agents:
        obs, _, _, _, infos = env.step(pol.act(obs))
        steps += 1
        for info in infos.values():
            if info["qp_status"] == QPStatus.OPTIMAL:
                optimal += 1
                assert np.all(info["barrier"] >= 0), (steps, info)
    assert steps == env.unwrapped.max_cycles
    assert optimal >= 0.98 * 2 * steps


def test_ground_truth_ablation_is_safe():
    cfg = load_scenario("paper_single")
    rec = rollout(cfg, nominal_factory, [0], shield={"observe": "ground_truth"})
    assert unsafe_after_optimal(rec) == []
    assert optimal_fraction(rec) > 0.98
    # and through the wrapper, a short run
    env = SafetyShield(visform_env.parallel_env("paper_single"), observe="ground_truth")
    assert env.options.observe == "ground_truth"
    obs, _ = env.reset(seed=0)
    pol = NominalController.for_env(env)
    for _ in range(60):
        obs, _, _, _, infos = env.step(pol.act(obs))
        info = infos["R2"]
        assert info["qp_status"] == QPStatus.OPTIMAL and np.all(info["barrier"] >= 0)


# --------------------------------------------------------------------------- solvers, batching


@pytest.mark.slow
def test_clarabel_agrees_with_exact_along_an_episode():
    cfg = load_scenario("paper_single")
    env = BatchedSafetyShield(BatchedFormationEnv(cfg, 1, autoreset=False))
    pol = NominalController.for_env(env)
    clarabel = SafetyFilter(cfg, (1, 1), load_scenario(cfg, shield={"solver": "clarabel"}).shield)
    obs, _ = env.reset(seed=0)
    active = 0
    for _ in range(120):
        action = pol.act_batch(obs)
        ref = clarabel.filter(obs, action)  # the same frames: the same tracker state
        obs, _, _, _, info = env.step(action)
        res = info["shield"]
        np.testing.assert_array_equal(ref.status, res.status)
        np.testing.assert_allclose(ref.u_safe, res.u_safe, atol=1e-5)
        np.testing.assert_allclose(ref.action, res.action, atol=1e-5)
        active += int(res.active.sum())
    assert active > 20  # the comparison covered steps where the constraint binds


def test_batched_filter_equals_per_env_shield():
    """One SafetyFilter on (B, F) arrays, fed the frames and proposals of B wrapped envs,
    gives copy for copy the wrappers' results along their seeded episodes."""
    overrides = {"noise.pixel_std": 0.5, "episode.max_cycles": 150}
    cfg = load_scenario("paper_triangle", overrides)
    seeds = [5, 9]
    envs = [SafetyShield(visform_env.parallel_env(cfg)) for _ in seeds]
    pols = [NominalController.for_env(env) for env in envs]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
    batched = SafetyFilter(cfg, (len(seeds), 2))
    agents = envs[0].possible_agents
    active = 0
    for _ in range(150):
        acts = [pol.act(o) for pol, o in zip(pols, obs, strict=True)]
        stacked_obs = np.stack([[o[a] for a in agents] for o in obs])
        stacked_act = np.stack([[act[a] for a in agents] for act in acts])
        bres = batched.filter(stacked_obs, stacked_act)
        for b, env in enumerate(envs):
            obs[b], _, _, _, infos = env.step(acts[b])
            res = env.last_result
            np.testing.assert_allclose(res.u_safe[0], bres.u_safe[b], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(res.status[0], bres.status[b])
            np.testing.assert_array_equal(res.rows[0], bres.rows[b])
            np.testing.assert_allclose(res.slack[0], bres.slack[b], atol=1e-9)
            for i, a in enumerate(agents):
                assert infos[a]["shield_delta"] == pytest.approx(bres.delta[b, i], abs=1e-9)
        active += int(bres.active.sum())
    assert active > 20


def test_follower_leader_bound_tightens_rows_to_a_following_leader_and_boxes_it():
    """``shield.follower_leader_accel`` widens the position uncertainty of a leader that is
    itself a follower (R3's R2), never of the formation's leader, and the shield enforces it
    on that leader (issue 23): R2's input stays in the rate box around its last input
    (``rate_box_point``), so its second difference stays within ``a dt^2``, where without the
    bound it left it; R3's input differs; exact and Clarabel agree with the bound on."""
    cfg = load_scenario("paper_triangle", {"episode.max_cycles": 80})
    a, dt = cfg.resolved_contract.follower_leader_accel, cfg.drive().dt
    assert a > 0
    env = BatchedSafetyShield(BatchedFormationEnv(cfg, 1, autoreset=False))
    no_bound = load_scenario(cfg, shield={"follower_leader_accel": 0}).shield
    loose = SafetyFilter(cfg, (1, 2), no_bound)
    clarabel = SafetyFilter(cfg, (1, 2), load_scenario(cfg, shield={"solver": "clarabel"}).shield)
    lo, hi = loose.lb, loose.ub
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    r3_differs = loose_breaks = 0
    u_prev = np.zeros(2)
    for _ in range(80):
        action = rng.uniform(-1, 1, (1, 2, 2))
        ref, ref_cl = loose.filter(obs, action), clarabel.filter(obs, action)
        obs, _, _, _, info = env.step(action)
        res = info["shield"]
        u2 = res.u_safe[0, 0]
        box = rate_box_point(*u_prev, lo[0], lo[1], hi[0], hi[1], a, dt)
        assert box[0] - 1e-12 <= u2[0] <= box[2] + 1e-12
        assert box[1] - 1e-12 <= u2[1] <= box[3] + 1e-12
        assert second_difference_point(*u2, *u_prev, dt) <= a * dt**2
        r = ref.u_safe[0, 0]
        loose_breaks += second_difference_point(*r, *u_prev, dt) > a * dt**2
        np.testing.assert_array_equal(ref_cl.status, res.status)
        np.testing.assert_allclose(ref_cl.u_safe, res.u_safe, atol=1e-5)
        r3_differs += int(np.any(res.u_safe[0, 1] != ref.u_safe[0, 1]))
        u_prev = loose.model.action_to_input(res.action[0, 0].astype(np.float64))  # as applied
    assert r3_differs > 10 and loose_breaks > 10


def test_filter_batch_shape_must_end_in_the_followers():
    cfg = load_scenario("paper_triangle")
    with pytest.raises(ValueError, match=r"number of followers \(2\), got \(4, 3\)"):
        SafetyFilter(cfg, (4, 3))


def test_batched_env_copies_follow_the_single_envs():
    """The batched env behind the filter tracks the wrapped single envs (float32 rounding of
    the actions lets them drift apart only slowly)."""
    cfg = load_scenario("paper_triangle", {"noise.pixel_std": 0.5, "episode.max_cycles": 60})
    seeds = [5, 9]
    benv = BatchedSafetyShield(BatchedFormationEnv(cfg, len(seeds), autoreset=False))
    bpol = NominalController.for_env(benv)
    bobs, _ = benv.reset(seed=seeds)
    envs = [SafetyShield(visform_env.parallel_env(cfg)) for _ in seeds]
    pols = [NominalController.for_env(env) for env in envs]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
    for _ in range(60):
        bobs, *_ = benv.step(bpol.act_batch(bobs))
        for b, env in enumerate(envs):
            obs[b], *_ = env.step(pols[b].act(obs[b]))
            np.testing.assert_allclose(
                env.unwrapped.state_.poses[0], benv.state.poses[b], atol=1e-5
            )


def test_filter_result_shapes_and_fields():
    cfg = load_scenario("paper_triangle")
    core = FormationCore(cfg)
    state = core.new_state(3)
    core.reset(state, [np.random.default_rng(i) for i in range(3)])
    filt = SafetyFilter(cfg, (3, 2))
    rng = np.random.default_rng(0)
    action = rng.uniform(-1, 1, (3, 2, 2))
    res = filt.filter(core.observe(state), action)
    assert res.action.shape == (3, 2, 2) and res.action.dtype == np.float32
    for name in (
        "u_nominal",
        "u_safe",
        "slack",
        "rows",
        "barrier_est",
        "barrier_pred",
        "velocity_valid",
    ):
        assert getattr(res, name).shape == (3, 2, 2), name
    assert res.delta.shape == res.status.shape == res.active.shape == (3, 2)
    np.testing.assert_allclose(res.u_nominal, core.action_to_input(action))
    np.testing.assert_allclose(res.delta, np.linalg.norm(res.u_safe - res.u_nominal, axis=-1))
    np.testing.assert_array_equal(res.rows, core.slot_mask & state.visible)
    # the follower's estimate of h is the true one (noise-free camera, float32 observations)
    np.testing.assert_allclose(res.barrier_est[res.rows], state.barrier[res.rows], atol=1e-4)
    assert np.all(res.slack[~res.rows] == 0) and np.all(res.barrier_est[~res.rows] == 0)
    assert not res.velocity_valid.any()  # one frame gives no velocity yet


def test_filter_result_active_and_nominal_action_match_their_definitions():
    """The kernel's ``active`` and ``action_nominal`` are ``shield_active`` and the proposal
    mapped back, also for followers whose input is unusable (braked)."""
    cfg = load_scenario("paper_triangle")
    env = BatchedFormationEnv(cfg, 16, autoreset=False)
    filt = SafetyFilter(cfg, (16, 2))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for k in range(30):
        action = rng.uniform(-1.5, 1.5, (16, 2, 2))
        if k % 5 == 0:
            action[k % 16, 0] = np.nan
        res = filt.filter(obs, action)
        np.testing.assert_array_equal(res.active, shield_active(res.delta, res.status))
        np.testing.assert_array_equal(
            res.action_nominal, env.core.input_to_action(res.u_nominal).astype(np.float32)
        )
        obs, *_ = env.step(res.action)


# --------------------------------------------------------------------------- bad input


def _first_obs(scenario="paper_single", **sections):
    cfg = load_scenario(scenario, **sections)
    core = FormationCore(cfg)
    state = core.new_state(1)
    core.reset(state, [np.random.default_rng(0)])
    return cfg, core, state, core.observe(state)


def _truth(rel, vel, n_followers=1):
    rel = np.broadcast_to(np.asarray(rel, float), (1, n_followers, 2, 2)).copy()
    vel = np.broadcast_to(np.asarray(vel, float), (1, n_followers, 2, 2)).copy()
    return rel, vel


def _check_sane(res, cfg):
    lb, ub = np.array(cfg.robot.lower), np.array(cfg.robot.upper)
    assert np.all(np.isfinite(res.action)) and np.all(np.abs(res.action) <= 1)
    assert np.all(np.isfinite(res.u_safe))
    assert np.all(res.u_safe >= lb - 1e-12) and np.all(res.u_safe <= ub + 1e-12)
    assert set(np.unique(res.status)) <= {int(s) for s in QPStatus}
    assert np.all(np.isfinite(res.slack)) and np.all(np.isfinite(res.delta))
    # diagnostics may be -inf for a leader on the camera (h -> -inf), never NaN
    for name in ("barrier_est", "barrier_pred"):
        assert not np.any(np.isnan(getattr(res, name))), name


def test_nan_leader_velocity_gives_finite_action():
    cfg, core, state, obs = _first_obs(shield={"observe": "ground_truth"})
    filt = SafetyFilter(cfg, (1, 1))
    rel, vel = core.ground_truth(state)
    vel[..., 0, :] = np.nan
    res = filt.filter(obs, np.array([[[0.5, 0.3]]]), (rel, vel), state.visible)
    _check_sane(res, cfg)
    assert res.rows[0, 0, 0] and not res.velocity_valid[0, 0, 0]


def test_ground_truth_mode_needs_the_truth():
    cfg, _, _, obs = _first_obs(shield={"observe": "ground_truth"})
    filt = SafetyFilter(cfg, (1, 1))
    with pytest.raises(ValueError, match="ground_truth"):
        filt.filter(obs, np.zeros((1, 1, 2)))


DEGENERATE = {
    "optical_axis_1e-6": [1e-6, 0.0],
    "optical_axis_just_in_front": [1.5 * MIN_DEPTH, 0.0],
    "optical_axis_1e-3_offset": [1e-3, 0.1],
    "on_top_of_follower": [0.0, 0.0],
    "beside_follower": [0.0, 1.0],
    "behind_camera": [-1.0, 0.2],
    "far_behind": [-1e6, 3.0],
    "nan_position": [np.nan, 0.0],
    "inf_position": [np.inf, 0.0],
}


@pytest.mark.parametrize("vel", [[0.0, 0.9], [np.nan, np.nan]], ids=["vel", "nan_vel"])
@pytest.mark.parametrize("rel", list(DEGENERATE))
def test_degenerate_geometry_gives_finite_bounded_actions(rel, vel):
    cfg, _, state, obs = _first_obs(shield={"observe": "ground_truth"})
    filt = SafetyFilter(cfg, (1, 1))
    truth = _truth(DEGENERATE[rel], vel)
    visible = np.array([[[True, False]]])
    for action in ([0.5, 0.3], [-1.0, 1.0], [1.0, -1.0]):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            res = filt.filter(obs, np.array([[action]]), truth, visible)
        _check_sane(res, cfg)
        r = DEGENERATE[rel]
        if not (np.isfinite(r[0]) and r[0] > 0 and np.isfinite(r[1])):
            assert not res.rows[0, 0, 0]  # no row on a leader that is not in front
        assert not res.rows[0, 0, 1]  # the empty slot never gives a row


@pytest.mark.parametrize("x", [1e-12, MIN_DEPTH])
def test_leader_on_the_camera_plane_is_not_believed_safe(x):
    """0 < x_F <= MIN_DEPTH: camera.project says "not in front"; the filter must not take the
    leader for perfectly safe (h = 1)."""
    cfg, _, _, obs = _first_obs(shield={"observe": "ground_truth"})
    filt = SafetyFilter(cfg, (1, 1))
    res = filt.filter(
        obs, np.array([[[0.5, 0.3]]]), _truth([x, 0.0], [0.0, 0.9]), np.array([[[True, False]]])
    )
    _check_sane(res, cfg)
    assert (not res.rows[0, 0, 0]) or res.barrier_est[0, 0, 0] <= 0


def test_k64_close_leader_does_not_warn():
    """k = 64 (the largest BarrierConfig allows) with the leader almost on the camera: the
    powers overflow; the filter must neither warn nor return NaN (braking, INVALID, is fine)."""
    cfg, _, _, obs = _first_obs(barrier={"k": 64}, shield={"observe": "ground_truth"})
    filt = SafetyFilter(cfg, (1, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = filt.filter(
            obs,
            np.array([[[0.5, 0.3]]]),
            _truth([1e-6, 0.0], [0.0, 0.9]),
            np.array([[[True, False]]]),
        )
    _check_sane(res, cfg)


CRAFTED = {  # (m/a, n/b) in an observation that claims a detection
    "very_far": (0.0, -1e-9),
    "top_edge": (0.0, -1.0),
    "beyond_top_edge": (0.0, -2.0),
    "very_close": (0.0, -1e6),
    "far_right": (1e9, -0.5),
    "below_optical_centre": (0.0, 0.5),
    "nan_m": (np.nan, -0.5),
    "nan_n": (0.5, np.nan),
}


@pytest.mark.parametrize("slot", list(CRAFTED))
def test_crafted_camera_observations_give_finite_bounded_actions(slot):
    cfg, _, _, obs = _first_obs()
    filt = SafetyFilter(cfg, (1, 1))
    for _ in range(3):  # a first frame, then frames with a velocity estimate
        o = obs.copy()
        o[0, 0, 0:2] = CRAFTED[slot]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            res = filt.filter(o, np.array([[[0.5, 0.3]]]))
        _check_sane(res, cfg)


def test_out_of_view_leader_gives_no_row_and_is_reported():
    """R3 of the triangle sees R1 but not R2: one row, for R1; R2's slot has none."""
    cfg, core, state, obs = _first_obs("paper_triangle")
    filt = SafetyFilter(cfg, (1, 2))
    o = obs.copy()
    r3 = 1
    o[0, r3, SLOT_FEATURES : SLOT_FEATURES + 3] = 0.0  # R3's slot 1 (R2): not detected
    res = filt.filter(o, np.zeros((1, 2, 2)))
    np.testing.assert_array_equal(res.rows[0], [[True, False], [True, False]])
    assert res.slack[0, r3, 1] == 0 and res.barrier_est[0, r3, 1] == 0
    assert res.barrier_est[0, r3, 0] == pytest.approx(state.barrier[0, r3, 0], abs=1e-4)
    # R3 lost R2: never silent (issue 11), R2 keeps a plain OPTIMAL
    np.testing.assert_array_equal(res.status[0], [QPStatus.OPTIMAL, QPStatus.LOST])
    np.testing.assert_array_equal(res.lost[0], [[False, False], [False, True]])
    # R3's recovery with R1 still in view: back up (every bearing turns towards the optical
    # axis) and turn (left: no bearing of R2 was ever seen), R1's row holding
    assert res.u_safe[0, r3, 0] == pytest.approx(-RECOVERY_BACK_SPEED, abs=1e-6)
    assert 0 < res.u_safe[0, r3, 1] <= cfg.shield.recovery_turn_rate + 1e-9
    assert res.slack[0, r3, 0] == 0
    # nothing seen at all: no rows, every follower reports LOST; without recovery the
    # proposal passes unchanged, with it (the default) each stops and turns (to the left: no
    # bearing was ever seen) at the recovery rate
    o[..., 2 : 2 * SLOT_FEATURES : SLOT_FEATURES] = 0.0
    plain = SafetyFilter(cfg, (1, 2), dataclasses.replace(cfg.shield, recovery=False))
    res = plain.filter(o, np.full((1, 2, 2), 0.25))
    assert not res.rows.any()
    np.testing.assert_array_equal(res.status, QPStatus.LOST)
    np.testing.assert_allclose(res.action, 0.25)
    assert res.active.all()  # a lost leader is never a silent step
    filt.reset()
    res = filt.filter(o, np.full((1, 2, 2), 0.25))
    np.testing.assert_array_equal(res.status, QPStatus.LOST)
    np.testing.assert_allclose(res.u_safe[0], [[0.0, cfg.shield.recovery_turn_rate]] * 2)
    assert res.active.all() and res.lost[0, :, 0].all()


def test_reset_mask_restarts_tracks_of_masked_copies():
    cfg = load_scenario("paper_single")
    policy, shielded, _ = resolve_policy("cbf")
    assert shielded
    env = BatchedSafetyShield(BatchedFormationEnv(cfg, 2, autoreset=False))
    obs, _ = env.reset(seed=0)
    act = np.zeros((2, 1, 2))
    for _ in range(3):
        obs, _, _, _, info = env.step(act)
    assert info["shield"].velocity_valid[:, 0, 0].all()
    env.filter.reset(np.array([True, False]))
    obs, _, _, _, info = env.step(act)
    np.testing.assert_array_equal(info["shield"].velocity_valid[:, 0, 0], [False, True])


def test_the_result_is_the_dataclass_its_fields_make():
    """The filter fills its result's ``__dict__`` at once (``filter_result``), skipping the frozen
    dataclass's ``__init__``: the same object, equal, still frozen."""
    rng = np.random.default_rng(0)
    fields = {f.name: rng.normal(size=3) for f in dataclasses.fields(FilterResult)}
    fast = filter_result(**fields)
    slow = FilterResult(**fields)
    assert type(fast) is FilterResult and list(vars(fast)) == list(vars(slow))
    assert all(getattr(fast, k) is v is getattr(slow, k) for k, v in fields.items())
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.action = None


def test_the_results_record_fields_are_the_output_blocks_typed_slots():
    """``result_of_block`` reads each field as a record field of the output block: the same dtype,
    shape, strides and bytes as the field's typed view sliced at its slot (``RESULT_SLOTS``),
    and a view of the block, not a copy."""
    from visform.safety import filter as flt
    from visform.safety.filter_kernels import OUT_BYTES

    out = np.random.default_rng(0).integers(0, 256, (6, OUT_BYTES)).astype(np.uint8)
    res = flt.result_of_block(out, (3, 2))
    for name, (dt, at, width) in flt.RESULT_SLOTS.items():
        typed = out.view(dt)
        want = typed[:, at].reshape(3, 2) if width == 1 else typed[:, at : at + 2].reshape(3, 2, 2)
        got = getattr(res, name)
        assert (got.dtype, got.shape, got.strides) == (want.dtype, want.shape, want.strides), name
        assert got.tobytes() == want.tobytes() and np.shares_memory(got, out), name
    assert set(vars(res)) == {f.name for f in dataclasses.fields(FilterResult)}


def test_any_lost_is_a_wanted_leader_without_a_row():
    """``any_lost`` (the step's recovering flag) against its numpy definition: a slot in
    ``slot_mask`` whose leader is untracked or missed for more than ``missed_frames``."""
    from visform.safety.estimation import TE_AGE, TF_TRACKED, LeaderTracker
    from visform.safety.filter_kernels import P_MISSED_FRAMES, PARAM_NAMES, any_lost

    rng = np.random.default_rng(3)
    prm = np.zeros(len(PARAM_NAMES))  # any_lost reads missed_frames alone
    prm[P_MISSED_FRAMES] = 2.0
    est, _, tfl = LeaderTracker.outputs(8)
    for _ in range(200):
        est[:, :, TE_AGE] = rng.choice([0.0, 1.0, prm[P_MISSED_FRAMES], 9.0, np.nan], (8, 2))
        tfl[:, :, TF_TRACKED] = rng.random((8, 2)) < 0.8
        mask = rng.random((8, 2)) < 0.7
        rows = tfl[:, :, TF_TRACKED] & (est[:, :, TE_AGE] <= prm[P_MISSED_FRAMES])
        assert any_lost(est, tfl, mask, prm) == bool((mask > rows).any())
