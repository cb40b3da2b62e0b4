"""Command line: `tools/dmpel-sim <command> ...` (argparse subcommands).

Commands: setup, list, generate, expert-eval, eval (closed-loop evaluation of
a learned policy; the contract is in pipelines/RUNS.md), openloop (a policy's
actions on recorded demos, no simulator).
"""

import argparse
import json
import os
import sys
import time

from .errors import SimError
from .render_meshes import DEFAULT_MAX_FACES, DEFAULT_MIN_KEEP, RenderMeshes


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        sys.stderr.write(f"error: {message}\n")
        sys.stderr.write(f"hint: run `{self.prog} --help`\n")
        sys.exit(2)


def _default_workers():
    return max(1, min(2, os.cpu_count() or 1))


def _add_common(p):
    p.add_argument("--suite", required=True, help="libero_object | libero_spatial | libero_goal | libero_90 | libero_10")
    p.add_argument("--tasks", default="all", help="task indices: all | 3 | 0-9 | 0,2,5-7 (default all)")
    p.add_argument("--workers", type=int, default=_default_workers(), help="worker processes (default: 2 or #cores)")


def build_parser():
    ap = _Parser(prog="dmpel-sim", description="LIBERO demonstrations from scripted experts (real LIBERO simulator).")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("setup", help="check the simulator environment (the wrapper creates it)")
    p.set_defaults(func=cmd_setup)

    p = sub.add_parser("list", help="list a suite's tasks, their goals and whether the expert handles them")
    p.add_argument("--suite", required=True)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("generate", help="write LIBERO-format demo files from fresh initial placements")
    _add_common(p)
    p.add_argument("--demos", type=int, default=50, help="successful demos per task (default 50)")
    p.add_argument("-o", "--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--max-attempts", type=int, default=None, help="attempts per task (default 2*demos+10)")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="STD",
                   help="std of independent Gaussian noise added to the expert's position action at every "
                        "step, executed and recorded (the expert corrects it; default 0: none)")
    p.add_argument("--tail-steps", type=int, default=0, metavar="N",
                   help="after success, record up to N more steps of the expert's release and retreat "
                        "(the gripper open after letting go; default 0: stop a few steps into the release)")
    _add_render(p, "the demos' cameras draw")
    p.add_argument("--compress", type=int, default=None, metavar="LEVEL",
                   help="gzip level for datasets (default: none, like LIBERO)")
    p.add_argument("--policy", default=None, metavar="CHECKPOINT_DIR",
                   help="handover demos (DAgger-style): this policy acts first, then the expert takes over and "
                        "finishes; only the expert's part is recorded (see --handover)")
    p.add_argument("--handover", default="10-70", metavar="LO-HI",
                   help="with --policy: the policy's steps before the expert takes over, drawn per attempt "
                        "(seeded) from LO..HI; an attempt where the policy lifts the object or solves the task "
                        "first writes nothing (default 10-70)")
    p.add_argument("--slots", default=None, help="with --policy: the policy's lifelong slot of each task "
                                                 "(default: position in --tasks)")
    _add_action(p)
    p.add_argument("--base", default=None, metavar="DIR",
                   help="start each task's file with the demos of DIR's file for that task (copied; DIR is "
                        "only read): the aggregated dataset of a DAgger round")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("expert-eval", help="expert success on LIBERO's 50 fixed initial states (upper bound)")
    _add_common(p)
    p.add_argument("--episodes", type=int, default=50, help="fixed initial states per task, 1-50 (default 50)")
    _add_render(p, "the env is built with (the expert renders nothing; recorded in the report)")
    p.add_argument("-o", "--out", default=None, help="write the JSON report here")
    p.set_defaults(func=cmd_expert_eval)

    p = sub.add_parser("eval", help="closed-loop success of a policy checkpoint on LIBERO's fixed initial states")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", metavar="CHECKPOINT_DIR",
                     help="checkpoint folder (policy.safetensors + policy.json), run by the dmpel_py module")
    who.add_argument("--policy-factory", metavar="MODULE:CALLABLE",
                     help="an in-process Python policy instead (tests, references), "
                          "e.g. dmpel_sim.evaluate:ExpertPolicy")
    p.add_argument("--suite", required=True, help="libero_object | libero_spatial | libero_goal | libero_90 | libero_10")
    p.add_argument("--tasks", required=True, help="suite task ids in learning order, e.g. 0,1,2 or 0-9")
    p.add_argument("--slots", default=None, help="lifelong slot of each task (default: position in --tasks)")
    p.add_argument("--split", required=True, help="selection (init states 0-24) | report (25-49)")
    p.add_argument("--episodes", type=int, required=True, help="episodes per task, 1-25 (episode i: i-th state of the split)")
    p.add_argument("--workers", type=int, default=_default_workers(), help="worker processes (default: 2 or #cores)")
    p.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default: per suite)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--t-syn", type=int, default=1, help="router synchronisation interval in steps (default 1)")
    p.add_argument("--top-k", type=int, default=None, help="keep the K largest router coefficients per sub-module")
    _add_action(p)
    p.add_argument("--video", default=None, metavar="DIR", help="agentview video of the first episode of each task")
    p.add_argument("--record-coefficients", action="store_true",
                   help="store the router coefficients of the first episode of the first task")
    _add_render(p, "the policy's cameras draw")
    p.add_argument("--out", required=True, help="the dmpel.eval JSON file to write")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("bench-render", help="ms per step without cameras, with original and simplified meshes; "
                                            "pixel difference of the simplified renders")
    p.add_argument("--tasks", nargs="+", default=["libero_object:0"], metavar="SUITE:TASKS",
                   help="e.g. libero_object:0 libero_spatial:0 libero_90:2,46 (default libero_object:0)")
    p.add_argument("--max-faces", default=f"{DEFAULT_MAX_FACES}/{DEFAULT_MIN_KEEP:g}",
                   help="budgets to compare, comma-separated FACES[/MIN_KEEP]: a mesh keeps max(FACES, MIN_KEEP x "
                        f"its faces) (default {DEFAULT_MAX_FACES}/{DEFAULT_MIN_KEEP:g})")
    p.add_argument("--steps", type=int, default=60, help="expert steps replayed per variant and round (default 60)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds; medians are reported (default 3)")
    p.add_argument("--out", default=None, help="write the dmpel.bench_render JSON here")
    p.add_argument("--image", default=None, help="write a side-by-side PNG of the first task's renders here")
    p.set_defaults(func=cmd_bench_render)

    p = sub.add_parser("openloop", help="a policy checkpoint's actions on recorded demos vs. the demos' (no simulator)")
    p.add_argument("--policy", required=True, metavar="CHECKPOINT_DIR", help="checkpoint folder, run by dmpel_py")
    p.add_argument("--demos", required=True, metavar="FILE", help="a LIBERO-format demo file (HDF5)")
    p.add_argument("--episodes", type=int, default=None, help="the first N demos of the file (default: all)")
    p.add_argument("--slot", type=int, default=0, help="lifelong slot of the demos' task (default 0)")
    p.add_argument("--t-syn", type=int, default=1, help="router synchronisation interval in steps (default 1)")
    p.add_argument("--top-k", type=int, default=None, help="keep the K largest router coefficients per sub-module")
    _add_action(p)
    p.add_argument("--render-meshes", type=_render_kind, default=None, metavar="simplified|original",
                   help="the render the demo file must record (error if it records the other; default: any)")
    p.add_argument("--out", default=None, help="also write the dmpel.openloop JSON report here")
    p.set_defaults(func=cmd_openloop)
    return ap


def _render_kind(text):
    try:
        return RenderMeshes(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"unknown render-mesh kind '{text}' (choose simplified or original)")


ACTIONS = ("mode", "sample", "gripper-sign")


def _add_action(p):
    p.add_argument("--action", choices=ACTIONS, default=None,
                   help="how the action is read from the policy's mixture: mode (the likeliest mode's mean; "
                        "default), sample (a mode drawn by its weight, seeded by --seed; one stream per "
                        "worker), gripper-sign (gripper +-1 by the side with more mass, arm from that side's "
                        "strongest mode)")


def _add_render(p, what):
    p.add_argument("--render-meshes", type=_render_kind, default=RenderMeshes.SIMPLIFIED,
                   metavar="simplified|original",
                   help=f"visual meshes {what}: simplified (decimated copies, 4x cheaper; default) or original "
                        "(LIBERO's; use it for policies trained on LIBERO's released datasets)")


def cmd_bench_render(args):
    from . import env as E
    from .bench import bench_render

    specs = []
    for item in args.tasks:
        if ":" not in item:
            raise SimError(f"bad --tasks entry '{item}'", hint="use SUITE:TASKS, e.g. libero_object:0")
        suite, spec = item.split(":", 1)
        E.check_suite(suite)
        specs.append((suite, spec))
    budgets = []
    for item in args.max_faces.split(","):
        faces, _, keep = item.strip().partition("/")
        try:
            budgets.append((int(faces), float(keep) if keep else DEFAULT_MIN_KEEP))
        except ValueError:
            raise SimError(f"bad --max-faces '{args.max_faces}'",
                           hint="a comma-separated list of FACES or FACES/MIN_KEEP, e.g. 1000,2000/0.1")
    if not budgets or min(b[0] for b in budgets) < 4 or not all(0 <= b[1] <= 1 for b in budgets):
        raise SimError(f"bad --max-faces '{args.max_faces}' (at least 4 faces, min_keep in 0-1)")
    if args.steps < 1 or args.rounds < 1:
        raise SimError("--steps and --rounds must be at least 1")
    return bench_render(specs, budgets, steps=args.steps, rounds=args.rounds, out=args.out, image=args.image)


def _check_workers(args):
    if args.workers < 1:
        raise SimError(f"--workers must be at least 1 (got {args.workers})")


def cmd_setup(args):
    from . import env as E

    E.suite_tasks("libero_object")
    from . import render_meshes as RM

    t0 = time.time()
    store, n_meshes = RM.prebuild()
    mesh_s = round(time.time() - t0, 1)
    import h5py
    import mujoco
    import numpy
    import robosuite

    try:
        import dmpel_py

        policy_module = dmpel_py.__file__
    except ImportError:
        policy_module = None
    print(
        json.dumps(
            {
                "mujoco": mujoco.__version__,
                "robosuite": robosuite.__version__,
                "numpy": numpy.__version__,
                "h5py": h5py.__version__,
                "LIBERO_CONFIG_PATH": os.environ.get("LIBERO_CONFIG_PATH"),
                "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
                "dmpel_py": policy_module,
                "render_meshes": {"dir": str(store.dir), "simplified": n_meshes, "seconds": mesh_s},
            }
        )
    )
    return 0


def cmd_list(args):
    from . import env as E
    from .bddl import expert_support, read_bddl

    E.check_suite(args.suite)
    rows = []
    for t in E.suite_tasks(args.suite):
        b = read_bddl(t.bddl_path)
        ok, why = expert_support(b)
        rows.append(
            {
                "index": t.index,
                "name": t.name,
                "goal": b.goal,
                "supported": ok,
                "why_not": why,
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            mark = "expert" if r["supported"] else "-"
            goal = " ".join("(" + " ".join(g) + ")" for g in r["goal"])
            print(f"{r['index']:3d}  {mark:10s}  {r['name']}  {goal}")
    return 0


def cmd_generate(args):
    from . import env as E
    from .generate import generate

    E.check_suite(args.suite)
    _check_workers(args)
    if args.demos < 1:
        raise SimError(f"--demos must be at least 1 (got {args.demos})")
    if args.compress is not None and not 0 <= args.compress <= 9:
        raise SimError(f"--compress must be 0-9 (got {args.compress})")
    if args.max_attempts is not None and args.max_attempts < 1:
        raise SimError(f"--max-attempts must be at least 1 (got {args.max_attempts})")
    policy = handover = slots = None
    if args.policy is not None:
        from .evaluate import _checkpoint_files, parse_id_list
        from .handover import HandoverRange

        _checkpoint_files(args.policy)
        handover = HandoverRange.parse(args.handover)
        policy = {"kind": "checkpoint", "path": os.path.abspath(args.policy), "t_syn": 1, "top_k": None,
                  "action": args.action, "action_seed": args.seed}
        slots = parse_id_list(args.slots, "slot list") if args.slots is not None else None
    elif args.slots is not None or args.action is not None:
        raise SimError("--slots and --action choose how the --policy acts; there is no --policy")
    if args.base is not None and not os.path.isdir(args.base):
        raise SimError(f"--base {args.base}: no such folder")
    generate(args.suite, args.tasks, args.demos, args.out, seed=args.seed, workers=args.workers,
             max_attempts=args.max_attempts, compression=args.compress, render_meshes=args.render_meshes,
             action_noise=args.action_noise, tail_steps=args.tail_steps, policy=policy, handover=handover,
             slots=slots, base=args.base)
    return 0


def cmd_expert_eval(args):
    from . import env as E
    from .generate import expert_eval

    E.check_suite(args.suite)
    _check_workers(args)
    rep = expert_eval(args.suite, args.tasks, episodes=args.episodes, workers=args.workers, out=args.out,
                      render_meshes=args.render_meshes)
    print(json.dumps({"suite": rep["suite"], "episodes": rep["episodes"], "successes": rep["successes"],
                      "success_rate": rep["success_rate"]}))
    return 0


def cmd_eval(args):
    from . import env as E
    from .evaluate import evaluate, parse_id_list

    E.check_suite(args.suite)
    _check_workers(args)
    if args.t_syn < 1:
        raise SimError(f"--t-syn must be at least 1 (got {args.t_syn})")
    if args.top_k is not None and args.top_k < 1:
        raise SimError(f"--top-k must be at least 1 (got {args.top_k})")
    tasks = parse_id_list(args.tasks, "task list")
    slots = parse_id_list(args.slots, "slot list") if args.slots is not None else None
    if args.policy is not None:
        spec = {"kind": "checkpoint", "path": os.path.abspath(args.policy), "t_syn": args.t_syn, "top_k": args.top_k,
                "action": args.action, "action_seed": args.seed}
        label = args.policy
    else:
        spec = {"kind": "factory", "target": args.policy_factory, "kwargs": {}}
        label = "factory:" + args.policy_factory
    rep = evaluate(args.suite, tasks, args.split, args.episodes, spec, label, args.out, slots=slots,
                   workers=args.workers, max_steps=args.max_steps, seed=args.seed, video_dir=args.video,
                   record_coefficients=args.record_coefficients, render_meshes=args.render_meshes)
    print(json.dumps({"out": args.out, "success_rate": [t["success_rate"] for t in rep["tasks"]],
                      "wall_s": rep["wall_s"]}))
    return 0


def cmd_openloop(args):
    from .openloop import format_table, openloop

    if args.episodes is not None and args.episodes < 1:
        raise SimError(f"--episodes must be at least 1 (got {args.episodes})")
    if args.t_syn < 1:
        raise SimError(f"--t-syn must be at least 1 (got {args.t_syn})")
    if not os.path.isfile(args.demos):
        raise SimError(f"{args.demos}: no such demo file")
    rep = openloop(os.path.abspath(args.policy), args.demos, episodes=args.episodes, slot=args.slot,
                   t_syn=args.t_syn, top_k=args.top_k, render_meshes=args.render_meshes, action=args.action)
    if args.out:
        from .hdf5io import write_json_atomic

        write_json_atomic(args.out, rep)
    print(format_table(rep))
    return 0


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except SimError as e:
        sys.stderr.write(f"error: {e.message}\n")
        if e.hint:
            sys.stderr.write(f"hint: {e.hint}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        return 130
