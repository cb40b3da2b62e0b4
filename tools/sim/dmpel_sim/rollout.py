"""Episodes: solve without cameras (recording states/actions), then re-render."""

import hashlib

import numpy as np

from . import env as E
from .expert import SETTLE_STEPS, PickPlaceExpert

MAX_STEPS = 400           # hard cap per episode (20 s of robot time)
SUCCESS_HOLD = 3          # success must hold this many consecutive steps


def episode_seed(seed, suite, task_index, attempt):
    """A 32-bit seed derived from (seed, suite, task, attempt); stable across runs."""
    h = hashlib.sha256(f"{seed}:{suite}:{task_index}:{attempt}".encode()).digest()
    return int.from_bytes(h[:4], "little")


def sample_fresh_state(env, ep_seed):
    """A new initial placement from the task's own placement distribution."""
    np.random.seed(ep_seed)
    E.reset_env(env)
    return env.sim.get_state().flatten().copy()


def run_expert(env, bddl_text, init_state, record=True, max_steps=MAX_STEPS, seed=0, action_noise=0.0,
               tail_steps=0):
    """Run the expert from `init_state` (pre-settle), cameras off; `init_state` None: take
    over the env as it stands (already settled, e.g. where a policy left it; see
    handover.py): nothing is reset, no settle steps run, and recording starts at once.

    Returns dict(success, steps, states, actions, model_xml, init_state, failed):
    the settle no-ops are executed but not recorded (as LIBERO drops its first
    steps); `init_state` is the state after settling = states[0].

    `action_noise` > 0: every recorded step adds independent N(0, action_noise²)
    noise (seeded by `seed`) to the three position dimensions of the expert's action,
    clipped to [-1, 1], and executes and records that noisy action, so `actions` is
    what was executed and replays as a clean demo's does. The expert reads the state at every step and
    corrects the drift, so the demos visit states off its own path together with the
    actions that lead back (noise injection at collection, for closed-loop robustness).
    The noise is independent per step, so it has mean 0 given the state.

    `tail_steps` > 0: once the episode has succeeded (released, success held), the expert
    goes on for up to that many more recorded steps (the rest of its release, then its
    retreat upwards with the gripper open), so the demo shows the open gripper after the
    release and not only the release's first steps; it stops early when the expert is
    done or the success predicate no longer holds.
    """
    E.set_cameras(env, False)
    settle = SETTLE_STEPS
    if init_state is not None:
        E.set_sim_state(env, init_state)
    expert = PickPlaceExpert(env, bddl_text, rng=np.random.default_rng(seed))
    if init_state is None:
        settle = 0  # the scene has settled: plan from it now
        expert.take_over()
    noise_rng = np.random.default_rng([seed, 0x4E4F495345])
    states, actions = [], []
    hold = 0
    success = False
    tail = 0
    for t in range(max_steps):
        recording = t >= settle
        if record and recording:
            states.append(env.sim.get_state().flatten().copy())
        a = np.asarray(expert.act(), dtype=np.float64)
        if action_noise > 0 and recording:
            a = a.copy()
            a[:3] = np.clip(a[:3] + noise_rng.normal(0.0, action_noise, 3), -1.0, 1.0)
        if record and recording:
            actions.append(a)
        env.step(a)
        if env._check_success():
            hold += 1
        else:
            hold = 0
        if success:
            if hold == 0:  # this step undid the success: not recorded, so the demo ends succeeded
                if record:
                    states.pop()
                    actions.pop()
                break
            tail -= 1
            if tail <= 0 or expert.done:
                break
            continue
        if hold >= SUCCESS_HOLD and expert.phase in ("release", "retreat") and expert.phase_t >= 4:
            success = True
            tail = tail_steps
            if tail <= 0:
                break
            continue
        if expert.done:
            success = hold > 0
            break
    out = {
        "success": bool(success),
        "steps": t + 1,
        "recorded": len(actions),
        "failed": expert.failed,
    }
    if record:
        out["states"] = np.asarray(states)
        out["actions"] = np.asarray(actions)
        out["model_xml"] = env.sim.model.get_xml()
        out["init_state"] = out["states"][0] if states else None
    return out


def render_states(env, states):
    """Observations for each recorded state, by replaying states (no dynamics).

    Follows LIBERO's create_dataset.py: images straight from robosuite
    (IMAGE_CONVENTION 'opengl', i.e. vertically flipped), ee_states =
    eef_pos + axis-angle(eef_quat), robot_states = gripper_qpos + eef_pos +
    eef_quat.  obs[t] is the observation at states[t] (before actions[t]).
    """
    import robosuite.utils.transform_utils as T

    E.set_cameras(env, True)
    agent, eye, grip, joints, ee, robot, poses = [], [], [], [], [], [], []
    names, bodies = object_bodies(env)
    for s in states:
        obs = E.set_sim_state(env, s)
        d = env.sim.data._data
        poses.append(np.concatenate([np.concatenate([d.xpos[b], d.xquat[b]]) for b in bodies]) if bodies else np.zeros(0))
        agent.append(obs["agentview_image"])
        eye.append(obs["robot0_eye_in_hand_image"])
        grip.append(obs["robot0_gripper_qpos"])
        joints.append(obs["robot0_joint_pos"])
        ee.append(np.hstack((obs["robot0_eef_pos"], T.quat2axisangle(obs["robot0_eef_quat"]))))
        robot.append(env.get_robot_state_vector(obs))
    E.set_cameras(env, False)
    ee = np.stack(ee, axis=0)
    return {
        "agentview_rgb": np.stack(agent, axis=0).astype(np.uint8),
        "eye_in_hand_rgb": np.stack(eye, axis=0).astype(np.uint8),
        "gripper_states": np.stack(grip, axis=0),
        "joint_states": np.stack(joints, axis=0),
        "ee_states": ee,
        "ee_pos": ee[:, :3],
        "ee_ori": ee[:, 3:],
        "robot_states": np.stack(robot, axis=0),
        "object_poses": np.stack(poses, axis=0).astype(np.float64),
        "object_names": names,
    }


def object_bodies(env):
    """The task's movable objects (LIBERO's objects_dict, sorted by name) and their root
    body ids: what `obs/object_poses` records, 7 values each (world position xyz, then
    orientation quaternion wxyz)."""
    names = sorted(getattr(env, "objects_dict", {}) or {})
    return names, [int(env.obj_body_id[n]) for n in names]


def replay_actions(env, init_state, actions):
    """Step recorded actions from a recorded (post-settle) init state; success?"""
    E.set_cameras(env, False)
    E.set_sim_state(env, init_state)
    ok = False
    for a in actions:
        env.step(np.asarray(a))
        ok = bool(env._check_success())
    return ok
