"""Simplified render meshes: physics untouched, fewer faces drawn, close renders, and a
store that never loads a missing, corrupt, stale or half-written mesh."""

import json

import numpy as np
import pytest

from conftest import run_tool


def _sphere_obj(path, n=60):
    """A UV sphere with texture coordinates: 2*n*(n-1) triangles, written as OBJ."""
    lines = []
    for i in range(n + 1):
        th = np.pi * i / n
        for j in range(n + 1):
            ph = 2 * np.pi * j / n
            lines.append(f"v {np.sin(th) * np.cos(ph):.6f} {np.sin(th) * np.sin(ph):.6f} {np.cos(th):.6f}")
            lines.append(f"vt {j / n:.6f} {1 - i / n:.6f}")
    faces = 0
    for i in range(n):
        for j in range(n):
            a, b = i * (n + 1) + j + 1, i * (n + 1) + j + 2
            c, d = a + n + 1, b + n + 1
            if i > 0:
                lines.append(f"f {a}/{a} {c}/{c} {b}/{b}")
                faces += 1
            if i < n - 1:
                lines.append(f"f {b}/{b} {c}/{c} {d}/{d}")
                faces += 1
    path.write_text("\n".join(lines) + "\n")
    return faces


def test_msh_round_trip_and_decimation(tmp_path):
    from dmpel_sim import render_meshes as RM

    src = tmp_path / "sphere.obj"
    faces = _sphere_obj(src)
    assert RM.face_count(src) == faces
    v, n, t, f = RM.decimate(src, 400)
    assert len(f) <= 400 and len(f) > 100
    assert len(v) == len(n) == len(t) == 3 * len(f)  # a triangle soup with UVs per corner
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=0.1)  # still the sphere's surface
    assert (t >= -0.02).all() and (t <= 1.02).all()  # optimal placement may step a little past a seam
    p = tmp_path / "out.msh"
    p.write_bytes(RM.msh_bytes(v, n, t, f))
    v2, n2, t2, f2 = RM.read_msh(p)
    np.testing.assert_array_equal(v2, v.astype(np.float32))
    np.testing.assert_array_equal(f2, f)
    assert RM.decimate(src, faces) is None  # already within the budget


def test_store_rebuilds_missing_corrupt_and_stale(tmp_path):
    from dmpel_sim import render_meshes as RM

    src = tmp_path / "sphere.obj"
    _sphere_obj(src)
    store = RM.Store(max_faces=400, root=tmp_path / "store")
    out = store.get(src)
    stamp = json.loads(out.with_suffix(".json").read_text())
    assert stamp["settings"] == store.settings and stamp["source_sha256"] == RM.sha256_file(src)
    assert RM.sha256_file(out) == stamp["sha256"]
    good = out.read_bytes()
    store.notes.clear()

    # valid: loaded as it is, nothing rebuilt
    assert store.get(src) == out and store.notes == []
    # corrupt (truncated) -> rebuilt, and said with the file's name
    out.write_bytes(good[: len(good) // 2])
    assert store.get(src) == out and out.read_bytes() == good
    assert any(str(out) in n and "corrupt" in n for n in store.notes)
    # deleted -> rebuilt
    out.unlink()
    store.notes.clear()
    assert store.get(src) == out and out.read_bytes() == good
    assert any(str(out) in n for n in store.notes)
    # an interrupted build: the mesh written, its stamp not yet -> never loaded as valid
    out.with_suffix(".json").unlink()
    ok, why = store._valid(out, out.with_suffix(".json"), src, RM.sha256_file(src))
    assert not ok and "stamp" in why
    assert store.get(src) == out and out.with_suffix(".json").exists()
    # other settings live in another folder; a changed source gets another name
    other = RM.Store(max_faces=300, root=tmp_path / "store")
    assert other.dir != store.dir
    src.write_text(src.read_text() + "# changed\n")
    assert store.get(src) != out
    # no temporary left behind
    assert not [p for p in store.dir.iterdir() if p.name.endswith(".tmp")]


def test_store_refuses_a_bad_mesh_naming_it(tmp_path):
    from dmpel_sim import render_meshes as RM
    from dmpel_sim.errors import SimError

    bad = tmp_path / "broken.msh"
    bad.write_bytes(np.array([10, 10, 10, 5000], "<i4").tobytes() + b"\0" * 64)
    store = RM.Store(max_faces=400, root=tmp_path / "store")
    with pytest.raises(SimError) as e:
        store.get(bad)
    assert str(bad) in e.value.message and "corrupt" in e.value.message
    assert not list((tmp_path / "store").rglob("*.msh"))


def test_physics_identical_fewer_faces_close_renders(task_info):
    """LIBERO-Object task 0 built both ways from the same seed: the same states step by
    step (bit for bit), collision geoms unchanged, far fewer faces drawn, renders close."""
    from dmpel_sim import env as E
    from dmpel_sim.bench import drawn_faces
    from dmpel_sim.render_meshes import HIDDEN_GROUP, RenderMeshes

    envs = {}
    for kind in (RenderMeshes.ORIGINAL, RenderMeshes.SIMPLIFIED):
        np.random.seed(0)
        envs[kind], _, _ = E.make_env(task_info, cameras=True, render_meshes=kind)
    try:
        mo, ms = (envs[k].sim.model._model for k in (RenderMeshes.ORIGINAL, RenderMeshes.SIMPLIFIED))
        for field in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "body_quat"):
            np.testing.assert_array_equal(getattr(mo, field), getattr(ms, field), err_msg=field)
        col_o = [g for g in range(mo.ngeom) if mo.geom_contype[g] or mo.geom_conaffinity[g]]
        col_s = [g for g in range(ms.ngeom) if ms.geom_contype[g] or ms.geom_conaffinity[g]]
        assert len(col_o) == len(col_s)
        for a, b in zip(col_o, col_s):
            assert mo.geom(a).name == ms.geom(b).name
            for field in ("type", "size", "pos", "quat", "friction", "solref", "solimp", "margin"):
                np.testing.assert_array_equal(getattr(mo, "geom_" + field)[a], getattr(ms, "geom_" + field)[b])
            if mo.geom_dataid[a] >= 0 and mo.geom_type[a] == 7:  # a collision mesh: the same mesh
                ma, mb = mo.mesh(mo.geom_dataid[a]), ms.mesh(ms.geom_dataid[b])
                assert ma.name == mb.name
                assert mo.mesh_vertnum[ma.id] == ms.mesh_vertnum[mb.id]
        # every simplified twin is massless and drawn; its original is hidden
        swapped = envs[RenderMeshes.SIMPLIFIED].dmpel_swapped_meshes
        assert "basket_1_basket_vis" in swapped
        hidden = [g for g in range(ms.ngeom) if ms.geom_group[g] == HIDDEN_GROUP]
        assert len(hidden) >= len(swapped)
        fo, fs = drawn_faces(envs[RenderMeshes.ORIGINAL]), drawn_faces(envs[RenderMeshes.SIMPLIFIED])
        assert fs < 0.4 * fo, (fs, fo)

        init = E.fixed_init_states(task_info)[3]
        acts = np.random.default_rng(0).uniform(-1, 1, (40, 7))
        traj, imgs = {}, {}
        for kind, env in envs.items():
            np.random.seed(1)
            E.reset_env(env)
            E.set_cameras(env, False)
            E.set_sim_state(env, init)
            states = []
            for a in acts:
                env.step(a)
                states.append(env.sim.get_state().flatten().copy())
            traj[kind] = np.array(states)
            E.set_cameras(env, True)
            obs = E.set_sim_state(env, traj[kind][-1])
            imgs[kind] = np.stack([obs["agentview_image"], obs["robot0_eye_in_hand_image"]]).astype(np.float64)
            E.set_cameras(env, False)
        np.testing.assert_array_equal(traj[RenderMeshes.ORIGINAL], traj[RenderMeshes.SIMPLIFIED])
        diff = np.abs(imgs[RenderMeshes.ORIGINAL] - imgs[RenderMeshes.SIMPLIFIED]).mean()
        assert 0 < diff <= 4.0, diff
    finally:
        for env in envs.values():
            E.close_env(env)


def test_two_envs_in_one_process_render_their_own_scene(task_info):
    """robosuite renders into the newest EGL context; ours makes each env's current."""
    from dmpel_sim import env as E

    np.random.seed(0)
    a, _, _ = E.make_env(task_info, cameras=True)
    try:
        init = E.fixed_init_states(task_info)[0]
        E.set_cameras(a, True)
        first = E.set_sim_state(a, init)["agentview_image"].copy()
        np.random.seed(0)
        b, _, _ = E.make_env(E.suite_tasks("libero_object")[1], cameras=True)
        E.set_cameras(b, True)
        E.set_sim_state(b, E.fixed_init_states(task_info)[1])
        again = E.set_sim_state(a, init)["agentview_image"]
        np.testing.assert_array_equal(first, again)
        E.close_env(b)
    finally:
        E.close_env(a)


def test_render_meshes_flag_errors(tmp_path):
    r = run_tool("generate", "--suite", "libero_object", "--tasks", "0", "--demos", "1", "-o", tmp_path,
                 "--render-meshes", "fancy")
    assert r.returncode == 2
    assert "fancy" in r.stderr and "simplified" in r.stderr
    assert not list(tmp_path.iterdir())
