"""Command line: `tools/dmpel-sim <command> ...` (argparse subcommands).

Commands: setup, list, generate, expert-eval.  (A later `eval` command for
learned policies plugs in as one more subparser in `build_parser`.)
"""

import argparse
import json
import os
import sys

from .errors import SimError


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
    p.add_argument("--compress", type=int, default=None, metavar="LEVEL",
                   help="gzip level for datasets (default: none, like LIBERO)")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("expert-eval", help="expert success on LIBERO's 50 fixed initial states (upper bound)")
    _add_common(p)
    p.add_argument("--episodes", type=int, default=50, help="fixed initial states per task, 1-50 (default 50)")
    p.add_argument("-o", "--out", default=None, help="write the JSON report here")
    p.set_defaults(func=cmd_expert_eval)
    return ap


def _check_workers(args):
    if args.workers < 1:
        raise SimError(f"--workers must be at least 1 (got {args.workers})")


def cmd_setup(args):
    from . import env as E

    E.suite_tasks("libero_object")
    import h5py
    import mujoco
    import numpy
    import robosuite

    print(
        json.dumps(
            {
                "mujoco": mujoco.__version__,
                "robosuite": robosuite.__version__,
                "numpy": numpy.__version__,
                "h5py": h5py.__version__,
                "LIBERO_CONFIG_PATH": os.environ.get("LIBERO_CONFIG_PATH"),
                "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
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
    generate(args.suite, args.tasks, args.demos, args.out, seed=args.seed, workers=args.workers,
             max_attempts=args.max_attempts, compression=args.compress)
    return 0


def cmd_expert_eval(args):
    from . import env as E
    from .generate import expert_eval

    E.check_suite(args.suite)
    _check_workers(args)
    rep = expert_eval(args.suite, args.tasks, episodes=args.episodes, workers=args.workers, out=args.out)
    print(json.dumps({"suite": rep["suite"], "episodes": rep["episodes"], "successes": rep["successes"],
                      "success_rate": rep["success_rate"]}))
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
