"""How a sharded run ends, by the local command's rules: what each shard (one
`dmpel-data ... --only INPUT` run) printed, summed into the local run's closing lines and
exit code (0 ok, 1 nothing done, 3 finished but some inputs skipped).

A shard is a one-file run, so it prints no total of its own; its closing lines on stderr
("error: no file converted", "skipped N bad file(s): ...") are the shard's, not the
job's, and are dropped here: the job prints its own from all shards.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

# The wording of each subcommand's closing lines (src/bin/dmpel-data/cmd/*.rs).
TOTAL = {
    "convert": "converted {ok} of {n} files, {amount} in {secs:.1f} s",
    "cache-embeddings": "cached {ok} of {n} files, {amount} in {secs:.1f} s",
}
SKIPPED_FILES = {"convert": "skipped {n} bad file(s): {files}", "cache-embeddings": "skipped {n} file(s): {files}"}
NOTHING_DONE = {"convert": "error: no file converted", "cache-embeddings": "error: no file cached"}
# What a "wrote" line counts towards the total: input MiB (convert), frames (cache).
WROTE_AMOUNT = {
    "convert": re.compile(r"\(\d+ episodes, \d+ steps, ([0-9.]+) MiB -> "),
    "cache-embeddings": re.compile(r"\(\d+ episodes, (\d+) frames, "),
}


@dataclass
class Shard:
    """One shard's end: its exit code and what it printed."""

    what: str
    code: int
    stdout: str
    stderr: str

    def progress_lines(self) -> list[str]:
        """stdout: "wrote ..." / "up to date ..."."""
        return self.stdout.splitlines()

    def error_lines(self) -> list[str]:
        """stderr without the shard's own closing lines."""
        own = set(NOTHING_DONE.values())
        return [l for l in self.stderr.splitlines() if l not in own and not l.startswith("skipped ")]

    def ok(self) -> bool:
        # 3 from a one-file convert: written, with some episodes skipped
        return self.code in (0, 3)


@dataclass
class Summary:
    command: str
    total: int
    shards: list[Shard] = field(default_factory=list)
    # inputs that failed in the job itself (a worker lost on every try, a task error)
    lost: list[str] = field(default_factory=list)

    def add(self, s: Shard) -> None:
        self.shards.append(s)

    def closing_lines(self, secs: float, order: list[str]) -> tuple[list[str], list[str]]:
        """(stdout lines, stderr lines) the local command ends with; `order` is the
        listing's order of inputs, which the skipped list follows."""
        ok = [s for s in self.shards if s.ok()]
        failed = {s.what for s in self.shards if not s.ok()} | set(self.lost)
        out, err = [], []
        if self.total > 1:
            amount = 0.0
            for s in ok:
                for line in s.progress_lines():
                    m = WROTE_AMOUNT[self.command].search(line) if line.startswith("wrote ") else None
                    amount += float(m.group(1)) if m else 0.0
            shown = f"{amount:.1f} MiB" if self.command == "convert" else f"{int(amount)} frames"
            out.append(TOTAL[self.command].format(ok=len(ok), n=self.total, amount=shown, secs=secs))
        episodes = sum(l.startswith("error: skipped ") for s in ok for l in s.error_lines())
        if not failed and episodes == 0:
            return out, err
        if not ok:
            err.append(NOTHING_DONE[self.command])
            return out, err
        if failed:
            files = [w for w in order if w in failed]
            err.append(SKIPPED_FILES[self.command].format(n=len(files), files=", ".join(files)))
        if episodes:
            err.append(f"skipped {episodes} bad episode(s)")
        return out, err

    def exit_code(self) -> int:
        ok = any(s.ok() for s in self.shards)
        clean = all(s.code == 0 for s in self.shards) and not self.lost
        return 0 if clean else (3 if ok else 1)
