"""Write a LIBERO-layout demonstration file with h5py, as LIBERO's
`scripts/create_dataset.py` does: every key and attribute, synthetic content.

Used by the interop tests (tiny files) and by the convert benchmark (a file the size of
a real LIBERO task: 50 demos x ~120 steps, two 128x128 cameras).

    python tools/py/libero_fixture.py OUT.hdf5 --demos 50 --steps 120 --image 128
"""

import argparse
import json

import h5py
import numpy as np

INSTRUCTION = "put the cream cheese in the bowl — «fixture» ünïcode"


def smooth_images(rng, steps, size, phase, moving_camera=False):
    """Rendered-looking frames: a fixed textured scene (table, wall) with a few objects
    moving across it; the eye-in-hand camera pans over the scene. Like rendered LIBERO
    frames, they are noise-free and consecutive frames are nearly identical, which is
    what makes them compress; neither constant nor random, which matters for a
    throughput benchmark.
    """
    y, x = np.mgrid[0 : 2 * size, 0 : 2 * size].astype(np.float32) / size
    grain = np.sin(40.0 * x + 3.0 * np.sin(7.0 * y)) * 0.06 + rng.normal(0.0, 0.015, size=x.shape)
    scene = np.stack([0.55 + grain, 0.38 + 0.8 * grain, 0.22 + 0.5 * grain], axis=-1)
    scene[: size // 2] = [0.75, 0.78, 0.8]  # wall
    scene = np.clip(scene * 255.0, 0, 255).astype(np.uint8)
    colors = rng.integers(0, 255, size=(3, 3), dtype=np.uint8)
    frames = np.empty((steps, size, size, 3), dtype=np.uint8)
    r = max(size // 10, 1)
    for t in range(steps):
        s = t / max(steps, 1) + phase
        off = int(size / 2 * (1 + np.sin(2 * np.pi * s))) if moving_camera else size // 2
        frame = scene[off : off + size, off : off + size].copy()
        for k, c in enumerate(colors):
            cy = int(size * (0.55 + 0.3 * np.sin(2 * np.pi * (s + k / 3))))
            cx = int(size * (0.5 + 0.35 * np.cos(2 * np.pi * (s * (k + 1) + k / 3))))
            frame[max(cy - r, 0) : cy + r, max(cx - r, 0) : cx + r] = c
        frames[t] = frame
    return frames


def write_fixture(path, demos=2, steps=12, image=16, seed=0, extra_key=True):
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = "libero_tabletop_manipulation"
        grp.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_tabletop_manipulation",
                "domain_name": "robosuite",
                "language_instruction": INSTRUCTION,
            }
        )
        grp.attrs["macros_image_convention"] = "opengl"
        grp.attrs["bddl_file_name"] = "libero/bddl_files/libero_goal/put_the_cream_cheese_in_the_bowl.bddl"
        grp.attrs["bddl_file_content"] = "(define (problem LIBERO_Tabletop_Manipulation)\n  (:goal (And (In cream_cheese_1 bowl_1)))\n)\n"
        grp.attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": "Libero_Tabletop_Manipulation", "env_kwargs": {"control_freq": 20, "camera_heights": image}}
        )
        total = 0
        for d in range(demos):
            n = steps + (d % 3)
            total += n
            ep = grp.create_group(f"demo_{d}")
            obs = ep.create_group("obs")
            rewards = np.zeros(n, dtype=np.uint8)
            rewards[-1] = 1
            ep.create_dataset("actions", data=rng.uniform(-1, 1, size=(n, 7)))
            ep.create_dataset("states", data=rng.normal(size=(n, 79)))
            ep.create_dataset("robot_states", data=rng.normal(size=(n, 9)))
            ep.create_dataset("rewards", data=rewards)
            ep.create_dataset("dones", data=rewards.copy())
            obs.create_dataset("agentview_rgb", data=smooth_images(rng, n, image, d * 0.1))
            obs.create_dataset("eye_in_hand_rgb", data=smooth_images(rng, n, image, d * 0.1 + 0.5, moving_camera=True))
            obs.create_dataset("gripper_states", data=rng.normal(size=(n, 2)))
            obs.create_dataset("joint_states", data=rng.normal(size=(n, 7)))
            obs.create_dataset("ee_states", data=rng.normal(size=(n, 6)))
            obs.create_dataset("ee_pos", data=rng.normal(size=(n, 3)))
            obs.create_dataset("ee_ori", data=rng.normal(size=(n, 3)))
            if extra_key:
                # a key LIBERO does not write: kept all the same, with its dtype
                obs.create_dataset("object_ids", data=rng.integers(-5, 5, size=(n, 2), dtype=np.int32))
            ep.attrs["num_samples"] = n
            ep.attrs["model_file"] = f'<mujoco model="demo_{d}"><worldbody/></mujoco>'
            ep.attrs["init_state"] = rng.normal(size=79)
        grp.attrs["num_demos"] = demos
        grp.attrs["total"] = total


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--demos", type=int, default=2)
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--image", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    write_fixture(a.out, a.demos, a.steps, a.image, a.seed)


if __name__ == "__main__":
    main()
