"""Fast checks: BDDL goal parsing, task specs, argument errors."""

import pytest

from conftest import run_tool


def test_goal_parsing(task_info):
    from dmpel_sim.bddl import expert_support, read_bddl

    b = read_bddl(task_info.bddl_path)
    assert b.pick_place_goal() == ("in", "alphabet_soup_1", "basket_1_contain_region")
    assert b.objects["basket_1"] == "basket"
    assert expert_support(b) == (True, "")


def test_unsupported_goals():
    from dmpel_sim import env as E
    from dmpel_sim.bddl import expert_support, read_bddl

    goal = E.suite_tasks("libero_goal")
    support = [expert_support(read_bddl(t.bddl_path))[0] for t in goal]
    # open drawer / open drawer + put inside / push plate / turn on stove are not pick-and-place
    assert [i for i, ok in enumerate(support) if ok] == [1, 2, 4, 6, 8, 9]


def test_task_spec():
    from dmpel_sim.env import parse_task_spec
    from dmpel_sim.errors import SimError

    assert parse_task_spec("all", 10, "s") == list(range(10))
    assert parse_task_spec("0-2,5", 10, "s") == [0, 1, 2, 5]
    with pytest.raises(SimError, match="unknown task 10"):
        parse_task_spec("3-10", 10, "s")
    with pytest.raises(SimError, match="bad task spec 'x'"):
        parse_task_spec("x", 10, "s")


def _one_error_line(r, needle):
    assert r.returncode != 0
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    errors = [l for l in lines if l.startswith("error:")]
    assert len(errors) == 1, r.stderr
    assert needle in errors[0], errors[0]
    assert "Traceback" not in r.stderr
    assert all(l.startswith(("error:", "hint:")) for l in lines), r.stderr


def test_unknown_suite(tmp_path):
    r = run_tool("generate", "--suite", "libero_nope", "--tasks", "0", "--demos", "1", "-o", tmp_path)
    _one_error_line(r, "libero_nope")


def test_unknown_task(tmp_path):
    r = run_tool("generate", "--suite", "libero_object", "--tasks", "17", "--demos", "1", "-o", tmp_path)
    _one_error_line(r, "17")


def test_zero_demos(tmp_path):
    r = run_tool("generate", "--suite", "libero_object", "--tasks", "0", "--demos", "0", "-o", tmp_path)
    _one_error_line(r, "--demos")
    assert not any(tmp_path.iterdir())


def test_bad_integer(tmp_path):
    r = run_tool("generate", "--suite", "libero_object", "--demos", "many", "-o", tmp_path)
    _one_error_line(r, "many")


def test_unsupported_task(tmp_path):
    r = run_tool("generate", "--suite", "libero_goal", "--tasks", "0", "--demos", "1", "-o", tmp_path)
    _one_error_line(r, "task 0")


def test_expert_eval_bad_episodes():
    r = run_tool("expert-eval", "--suite", "libero_object", "--tasks", "0", "--episodes", "51")
    _one_error_line(r, "51")
