"""Minimal BDDL reader: language, objects, goal predicates (no env needed)."""

import re

from .errors import SimError


def _tokenize(text):
    text = re.sub(r";[^\n]*", "", text)
    return re.findall(r"\(|\)|[^\s()]+", text)


def parse_sexpr(text):
    """Parse BDDL text into nested lists of lower-level tokens."""
    stack = [[]]
    for tok in _tokenize(text):
        if tok == "(":
            stack.append([])
        elif tok == ")":
            if len(stack) < 2:
                raise SimError("malformed bddl: unbalanced ')'")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok)
    if len(stack) != 1:
        raise SimError("malformed bddl: unbalanced '('")
    return stack[0]


def _find(tree, key):
    for item in tree:
        if isinstance(item, list) and item and item[0] == key:
            return item
    return None


class BddlTask:
    """What the expert needs from a BDDL problem file."""

    def __init__(self, text):
        tree = parse_sexpr(text)
        if not tree or tree[0][0] != "define":
            raise SimError("malformed bddl: no (define ...) block")
        root = tree[0]
        lang = _find(root, ":language")
        self.language = " ".join(lang[1:]) if lang else ""
        self.objects = self._typed(_find(root, ":objects"))
        self.fixtures = self._typed(_find(root, ":fixtures"))
        init = _find(root, ":init")
        self.init = [[p[0].lower()] + [str(a) for a in p[1:]] for p in (init[1:] if init else []) if isinstance(p, list)]
        goal = _find(root, ":goal")
        self.goal = []
        if goal:
            body = goal[1]
            if isinstance(body, list) and body and body[0].lower() == "and":
                preds = body[1:]
            else:
                preds = [body]
            for p in preds:
                self.goal.append([p[0].lower()] + [str(a) for a in p[1:]])

    @staticmethod
    def _typed(block):
        out = {}
        if not block:
            return out
        names = []
        it = iter(block[1:])
        for tok in it:
            if tok == "-":
                typ = next(it)
                for n in names:
                    out[n] = typ
                names = []
            else:
                names.append(tok)
        return out

    def pick_place_goal(self):
        """(predicate, object, target) if the goal is one In/On predicate, else None."""
        if len(self.goal) != 1:
            return None
        pred = self.goal[0]
        if pred[0] not in ("in", "on") or len(pred) != 3:
            return None
        return pred[0], pred[1], pred[2]


def read_bddl(path):
    with open(path, "r", encoding="utf-8") as fh:
        return BddlTask(fh.read())


# Categories the pick-and-place expert cannot lift (flat, wider than the opening, no rim).
UNGRASPABLE = ("plate",)
DRAWER_SUFFIXES = ("_top_region", "_middle_region", "_bottom_region")


def expert_support(task):
    """(True, '') if the scripted expert handles this BddlTask, else (False, why)."""
    goal = task.pick_place_goal()
    if goal is None:
        return False, "goal is not a single In/On predicate"
    pred, obj, target = goal
    typ = task.objects.get(obj, "")
    if any(u in typ for u in UNGRASPABLE):
        return False, f"'{obj}' ({typ}) cannot be grasped (flat and wider than the gripper)"
    for suf in DRAWER_SUFFIXES:
        if target.endswith(suf):
            parent = target[: -len(suf)]
            ptype = task.objects.get(parent, task.fixtures.get(parent, ""))
            if "cabinet" in ptype and ["open", target] not in task.init:
                return False, f"'{target}' is a closed drawer (needs opening first)"
    return True, ""
