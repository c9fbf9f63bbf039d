"""The cascaded baseline controller flies the default model: hover, land, recover, protocols."""

import numpy as np
import pytest

from firmware_bridge.controller import DEFAULT_GAINS, MIXER, CascadedController, LandingController, mix
from flightsim import constants as C
from flightsim.model import ArDroneModel, state_at


def fly(model, ctl, target, steps):
    trace = []
    for _ in range(steps):
        s = model.raw_state()
        pwm = ctl.update(s[0:3], s[3:6], s[6:9], s[9:12], target)
        model.step_fast(pwm)
        trace.append(model.raw_state())
    return np.array(trace)


def test_mixer_inverts_the_wrench():
    t = mix(4.2, np.array([0.01, -0.02, 0.003]))
    wrench = MIXER @ t
    assert np.allclose(wrench, [4.2, 0.01, -0.02, 0.003], atol=1e-9)


def test_mixer_keeps_attitude_authority_when_saturated():
    t = mix(0.0, np.array([0.05, 0.0, 0.0]))  # zero collective: airmode lifts the floor
    assert (MIXER @ t)[1] == pytest.approx(0.05, rel=1e-6)
    assert t.min() >= C.thrust_newtons(0) - 1e-12


def test_holds_hover_within_2cm():
    m = ArDroneModel()
    m.reset(state_at((0.5, -0.5, -1.5)))
    ctl = CascadedController()
    tr = fly(m, ctl, np.array([0.5, -0.5, -1.5]), 200)
    err = np.linalg.norm(tr[:, 0:3] - [0.5, -0.5, -1.5], axis=1)
    assert err.max() < 0.02


def test_reaches_target_and_settles():
    m = ArDroneModel()
    m.reset(state_at((-1.5, 1.5, -1.2)))
    tr = fly(m, CascadedController(), np.array([0, 0, -1.7]), 200)
    assert np.linalg.norm(tr[-1, 0:3] - [0, 0, -1.7]) < 0.02


def test_recovers_from_45_degree_tilt():
    m = ArDroneModel()
    m.reset(state_at((0, 0, -2.0), euler=(np.radians(45), 0.0, 0.3)))
    tr = fly(m, CascadedController(), np.array([0, 0, -2.0]), 100)
    assert np.abs(tr[-1, 6:8]).max() < np.radians(2)
    assert np.linalg.norm(tr[-1, 0:3] - [0, 0, -2.0]) < 0.05
    assert -tr[:, 2].max() > 0.5  # never near the ground


def test_lands_from_2m_softly_and_cuts_motors():
    m = ArDroneModel()
    m.reset(state_at((0.3, 0.2, -2.0)))
    land = LandingController()
    touchdown_speed = None
    stopped = False
    for _ in range(400):
        s = m.raw_state()
        pwm, stopped = land.update(s[0:3], s[3:6], s[6:9], s[9:12])
        was_air = not m.on_ground()
        m.step_fast(pwm, stopped=stopped)
        if was_air and m.on_ground() and touchdown_speed is None:
            touchdown_speed = abs(m.raw_state()[5])
        if stopped:
            break
    assert stopped and land.landed
    assert touchdown_speed is not None and touchdown_speed < 0.5
    # motors off: it rests, and stays
    for _ in range(20):
        m.step_fast([0, 0, 0, 0], stopped=True)
    s = m.raw_state()
    assert m.on_ground() and abs(s[5]) < 1e-3
    assert np.hypot(s[0] - 0.3, s[1] - 0.2) < 0.05


def test_gains_fly_the_default_model_on_hard_starts():
    """Pins the documented gains: the hardest robustness corners (all angles at +-0.78) survive."""
    from firmware_bridge.pid_agents import PidAgent
    from training.evaluate import EpisodeSpec, run_episodes
    from training.protocols import robustness_start_states

    hard = [s for s in robustness_start_states() if np.count_nonzero(np.abs(s.quaternion_wxyz[1:]) > 0.1) >= 3]
    hard = hard[::4]
    res = run_episodes(PidAgent(DEFAULT_GAINS), [EpisodeSpec(s, {}) for s in hard], parallel=len(hard))
    assert all(r.survived for r in res)
    assert np.median([r.final_distance_m for r in res]) < 0.03


def test_recovers_from_upside_down_and_from_pitch_90():
    """The recovery protocol's two starts, (0, 0, 6) m z-up at pitch 90 deg and at roll 180 deg:
    the plain geometric attitude error is sin(angle) * axis, which is 0 upside down, so without
    the held error beyond 90 degrees the controller asks for no rotation and falls inverted."""
    from firmware_bridge.pid_agents import PidAgent
    from training import evaluate as E

    summary, _ = E.recovery(PidAgent())
    assert summary["survived"] and summary["final_distance_m"] < 0.05
    assert summary["upside_down"]["survived"] and summary["upside_down"]["final_distance_m"] < 0.05


def test_attitude_error_is_the_geometric_one_within_90_degrees_and_turns_beyond():
    from firmware_bridge.controller import attitude_error
    from flightsim.frames import rotation_rows_from_euler

    def rot(roll, pitch, yaw):
        return np.array(rotation_rows_from_euler(roll, pitch, yaw)).reshape(3, 3)

    level = rot(0, 0, 0)
    for angle in (0.1, 0.8, 1.5):  # sin(angle) about the roll axis, as Lee et al.
        assert np.allclose(attitude_error(level, rot(angle, 0, 0)), [np.sin(angle), 0, 0], atol=1e-9)
    for angle in (2.0, 3.0, np.pi):  # beyond 90 degrees: magnitude 1 about the roll axis, never 0
        e = attitude_error(level, rot(angle, 0, 0))
        assert np.isclose(np.linalg.norm(e), 1.0) and abs(e[0]) > 0.99
    assert attitude_error(level, rot(2.0, 0, 0))[0] > 0  # the short way round


def _observation_pid_final_distances(position_i, collective_i, perturbations) -> list[float]:
    from firmware_bridge.pid_agents import ObservationPidAgent
    from training.evaluate import PAPER_EPISODE, EpisodeSpec, run_episodes
    from training.protocols import robustness_start_states

    starts = robustness_start_states()[::27]  # 8 of the 216
    agent = ObservationPidAgent(position_i=position_i, collective_i=collective_i)
    specs = [EpisodeSpec(s, {**PAPER_EPISODE, "perturbations": perturbations}) for s in starts]
    return [r.final_distance_m for r in run_episodes(agent, specs, parallel=len(specs))]


def test_the_observation_pid_removes_a_model_error_offset_through_the_observations_integral():
    """20 % lighter: without an I term the cascade settles 0.1 m off; the observation's error
    integral as its I term (on the collective vertically) brings every start within 3 cm (as
    the firmware's integrators do)."""
    from flightsim.model import ModelOptions
    from training.perturbations import Perturbations

    lighter = Perturbations(model_options=ModelOptions(mass_scale=0.8))
    without = _observation_pid_final_distances((0.0, 0.0, 0.0), 0.0, lighter)
    with_integral = _observation_pid_final_distances((1.0, 1.0, 0.0), 0.8, lighter)
    assert min(without) > 0.05, without
    assert max(with_integral) < 0.03, with_integral


def test_the_observation_pid_is_a_function_of_the_observation():
    """No state of its own: the same observations in another order, or again, give the same
    actions (what makes its clone exact); it refuses the paper's 22-value observation."""
    from firmware_bridge.pid_agents import ObservationPidAgent
    from training.env import ArDroneGoToTargetEnv

    env = ArDroneGoToTargetEnv(observation="general")
    obs, _ = env.reset(seed=4)
    agent = ObservationPidAgent()
    seen = [obs.copy()]
    for _ in range(30):
        obs, *_ = env.step(agent.act(obs[None], [env])[0])
        seen.append(obs.copy())
    batch = np.stack(seen)
    forward = agent.act(batch, [env] * len(batch))
    backward = agent.act(batch[::-1].copy(), [env] * len(batch))[::-1]
    assert np.array_equal(forward, backward)
    assert np.abs(np.diff(forward, axis=0)).max() > 0.01  # it did fly: the actions changed
    with pytest.raises(ValueError, match="'general' observation"):
        agent.act(np.zeros((1, 22), np.float32), [env])


def test_the_firmware_flies_its_retuned_gains_better_than_its_first_ones():
    """Issue #23 item 1: the firmware's PID got the best classical controller's outer loops.
    Flown on the twin (the PID's 216 figures equal JSBSim's to 1e-6), the retune must beat the
    first set on the 216's mean distance and on each 1.5 m/s moving target, and keep 216/216."""
    from firmware_bridge.controller import GAINS_BEFORE_ISSUE_23
    from firmware_bridge.pid_agents import BEST_CLASSICAL_GAINS, PidAgent
    from firmware_bridge.vehicle import FirmwareConfig
    from training.evaluate import robustness, trajectories

    assert FirmwareConfig(hil_port=0).gains == DEFAULT_GAINS  # the vehicle (its hold, lander, failsafe) flies them
    assert all(getattr(DEFAULT_GAINS, k) == v for k, v in BEST_CLASSICAL_GAINS.items())
    figures = {}
    for name, gains in (("before", GAINS_BEFORE_ISSUE_23), ("now", DEFAULT_GAINS)):
        rob, _ = robustness(PidAgent(gains), simulator="twin")
        trajs, _ = trajectories(PidAgent(gains), speeds=(1.5,), simulator="twin")
        fast = {t["path"]: t["mean_distance_m"] for t in trajs}
        figures[name] = (rob["survived"], rob["mean_distance_m"], fast)
    (n0, mean0, fast0), (n1, mean1, fast1) = figures["before"], figures["now"]
    assert n1 == 216 and n0 == 216
    assert mean1 < mean0 - 0.01, figures  # measured 0.149 against 0.164 m
    assert all(fast1[p] < 0.9 * fast0[p] for p in fast0), figures  # 0.094/0.383/0.287 against 0.124/0.524/0.433 m


def test_the_lander_lands_as_softly_and_nearer_with_the_retuned_gains():
    """Issue #23 item 1, the failsafe lander: the retuned cascade lands every one of 50 seeded
    starts (1-3 m up, tilted up to 0.3 rad, moving up to 1 m/s per axis), touching down slower
    than 0.5 m/s and within 5 cm of where the landing began, no worse than the first gains.
    Measured: median / max touchdown 0.064 / 0.296 m/s (first gains 0.081 / 0.308), offset
    0.004 / 0.016 m (0.011 / 0.035)."""
    from firmware_bridge.controller import GAINS_BEFORE_ISSUE_23

    rng = np.random.default_rng(0)
    starts = [state_at(rng.uniform([-1, -1, -3], [1, 1, -1]), euler=rng.uniform(-0.3, 0.3, 3),
                       velocity_ned=rng.uniform(-1, 1, 3)) for _ in range(50)]
    figures = {}
    for name, gains in (("first", GAINS_BEFORE_ISSUE_23), ("retuned", DEFAULT_GAINS)):
        speeds, offsets = [], []
        for start in starts:
            m = ArDroneModel()
            m.reset(start)
            land = LandingController(controller=CascadedController(gains=gains))
            began, touchdown, stopped = None, 0.0, False
            for _ in range(1200):
                s = m.raw_state()
                pwm, stopped = land.update(s[0:3], s[3:6], s[6:9], s[9:12])
                began = np.array(s[0:2]) if began is None else began
                airborne = not m.on_ground()
                m.step_fast(pwm, stopped=stopped)
                if airborne and m.on_ground():
                    touchdown = abs(m.raw_state()[5])
                if stopped:
                    break
            assert stopped and land.landed, (name, start)
            speeds.append(touchdown)
            offsets.append(float(np.hypot(*(np.array(m.raw_state()[0:2]) - began))))
        figures[name] = (max(speeds), max(offsets))
    (speed0, offset0), (speed1, offset1) = figures["first"], figures["retuned"]
    assert speed1 < 0.5 and offset1 < 0.05, figures
    assert speed1 <= speed0 + 0.02 and offset1 <= offset0 + 0.005, figures


def test_the_predictor_predicts_the_state_the_delayed_action_meets():
    """The Smith predictor's one model: flown on JSBSim with a two-step action delay, the
    observation it predicts at step t is the one the environment gives at step t + 2 (the sent
    actions of the 'history' observation are what the motors fly in between, oldest first).
    Its rigid body is the plan's (flightsim.rigid_body: its own integration, not JSBSim's
    multistep integrators and their derivative history), so it is near, not exact: measured 1.6
    mm and 7-12 % of each part's largest one-step change at most; the pending actions in reverse
    order give 55 % on the attitude, a one-step prediction ~100 % on every part."""
    from firmware_bridge.pid_agents import PredictorPidAgent
    from policy.observation import OBSERVATION_LAYOUT as L
    from training.env import ArDroneGoToTargetEnv
    from training.perturbations import Perturbations

    env = ArDroneGoToTargetEnv(observation="history")
    obs, _ = env.reset(seed=3, options={"perturbations": Perturbations(action_delay_steps=2)})
    agent = PredictorPidAgent(2)
    predicted, seen = [], []
    for _ in range(40):
        predicted.append(agent.predicted_observation(obs))
        obs, _, term, trunc, _ = env.step(agent.act(obs[None], [env])[0])
        seen.append(obs)
        assert not (term or trunc)
    state = [L[k] for k in ("relative_position_ned", "rotation_matrix", "body_rates", "velocity_ned")]
    later = seen[1:-1]  # the observation two steps after each prediction (seen[k] is step k + 1's)
    errors = np.array([[np.abs(p[s] - o[s]).max() for s in state] for p, o in zip(predicted[:-2], later, strict=True)])
    moved = np.array([[np.abs(a[s] - b[s]).max() for s in state] for a, b in zip(seen[:-2], later, strict=True)])
    assert errors.max(axis=0)[0] < 3e-3, errors.max(axis=0)  # position within 3 mm over two steps
    assert (errors.max(axis=0) < 0.2 * moved.max(axis=0)).all(), (errors.max(axis=0), moved.max(axis=0))


def test_a_two_step_delay_crashes_the_best_classical_controller_and_not_its_predictor():
    """A 100 ms action delay (two control steps): the best classical controller crashes from
    every start tried, the same controller behind the predictor built for the delay survives
    each and ends at the target (on the twin; the 216 in docs/results.md)."""
    from firmware_bridge.pid_agents import PredictorPidAgent, best_classical_agent
    from training.evaluate import PAPER_EPISODE, EpisodeSpec, run_episodes
    from training.perturbations import Perturbations
    from training.protocols import robustness_start_states

    delay = Perturbations(action_delay_steps=2)
    specs = [EpisodeSpec(s, {**PAPER_EPISODE, "perturbations": delay}) for s in robustness_start_states()[::27]]
    plain = run_episodes(best_classical_agent(), specs, simulator="twin")
    predicted = run_episodes(PredictorPidAgent(2), specs, simulator="twin")
    assert not any(r.survived for r in plain)
    assert all(r.survived for r in predicted)
    assert max(r.final_distance_m for r in predicted) < 0.01, [r.final_distance_m for r in predicted]
    with pytest.raises(ValueError, match="delay_steps"):
        PredictorPidAgent(6)


def test_the_classical_controllers_by_name():
    """One table of names for `uav eval --controller` and training.ablation."""
    from firmware_bridge.pid_agents import PidAgent, PredictorPidAgent, classical_agent

    assert isinstance(classical_agent("pid"), PidAgent)
    assert classical_agent("best-classical").name == "best classical"
    assert classical_agent("predictor-2").delay_steps == 2
    assert isinstance(classical_agent("predictor-5"), PredictorPidAgent)
    with pytest.raises(ValueError, match="unknown controller 'predictor-6'; valid: best-classical, pid, predictor-1"):
        classical_agent("predictor-6")
