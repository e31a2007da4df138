"""The operator at the robot ([thesis] 5.4, 6.2): confirms each reset, may mark a rollout corrupted.

Before every rollout attempt `confirm_reset` asks: balls placed, launcher armed? After it,
with `review` on, the operator may mark the rollout corrupted (an obvious environment error,
e.g. the launcher fired late). Answers:

    before:  y / yes / <enter>  go          a / abort   stop the run (OperatorAbort)
    after:   y / ok / <enter>   valid       c [reason]  corrupted, repeated with the same params

Modes (env.operator): "terminal" (a prompt on stdin), "scripted" (answers from a list or a
file, one per prompt; running out of answers stops the run: never a guess), "auto" (always
go and valid; for dry runs against the sim twin only: the env refuses it for backend=wam).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path


class OperatorAbort(RuntimeError):
    """The operator stopped the run."""


class Operator:
    mode = "base"

    def _ask(self, prompt: str) -> str:
        raise NotImplementedError

    def confirm_reset(self, rollout_id: str, attempt: int) -> None:
        """Returns when the operator confirmed the reset; raises OperatorAbort otherwise."""
        while True:
            ans = self._ask(f"[{rollout_id}] attempt {attempt}: balls placed and launcher armed? "
                            "[y = go, a = abort] ").strip().lower()
            if ans in ("", "y", "yes"):
                return
            if ans in ("a", "abort"):
                raise OperatorAbort(f"operator aborted before rollout {rollout_id}")
            self._invalid(ans)

    def review(self, rollout_id: str, summary: str) -> str | None:
        """None if the rollout is valid, else the operator's reason for marking it corrupted."""
        while True:
            ans = self._ask(f"[{rollout_id}] {summary}. valid? [y = ok, c <reason> = corrupted] ").strip()
            low = ans.lower()
            if low in ("", "y", "yes", "ok"):
                return None
            if low == "c" or low.startswith("c ") or low.startswith("corrupted"):
                reason = ans.split(" ", 1)[1].strip() if " " in ans else "marked by the operator"
                return reason or "marked by the operator"
            if low in ("a", "abort"):
                raise OperatorAbort(f"operator aborted after rollout {rollout_id}")
            self._invalid(ans)

    def _invalid(self, ans: str) -> None:
        print(f"unrecognised answer {ans!r}")


class TerminalOperator(Operator):
    mode = "terminal"

    def _ask(self, prompt: str) -> str:
        try:
            return input(prompt)
        except EOFError:
            raise OperatorAbort("no operator at the terminal (stdin closed)") from None


class ScriptedOperator(Operator):
    """Answers from a queue; every prompt and answer is kept in `transcript`."""

    mode = "scripted"

    def __init__(self, answers):
        self.answers = deque(str(a) for a in answers)
        self.transcript: list[tuple[str, str]] = []

    def _ask(self, prompt: str) -> str:
        if not self.answers:
            raise OperatorAbort(f"the operator script ran out of answers at: {prompt.strip()}")
        ans = self.answers.popleft()
        self.transcript.append((prompt, ans))
        return ans

    def _invalid(self, ans: str) -> None:
        raise OperatorAbort(f"the operator script gave an unrecognised answer {ans!r}")


class AutoOperator(Operator):
    mode = "auto"

    def _ask(self, prompt: str) -> str:
        return "y"


def make_operator(mode: str, script=None, script_file: str | None = None) -> Operator:
    if mode == "terminal":
        return TerminalOperator()
    if mode == "auto":
        return AutoOperator()
    if mode == "scripted":
        answers = list(script or [])
        if script_file:
            answers += [ln.strip() for ln in Path(script_file).read_text().splitlines()]
        return ScriptedOperator(answers)
    raise ValueError(f"operator must be one of terminal, scripted, auto, got {mode!r}")
