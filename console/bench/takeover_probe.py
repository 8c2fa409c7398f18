"""When the simulated human would step in on a frozen policy's own episodes, and whether it takes successes.

The simulated human of headless training steps in once the task's `recoverable()` has said False for
`takeover_after` consecutive steps. This probe lets the policy run alone (nobody steps in) and records,
before every action, why `recoverable()` would say False (the task's `trouble_reason()`): an
irreversible failure ("terminal"), too little time left ("late") or the task's own sign of trouble
("in_trouble"). From the traces it counts,
for several values of `takeover_after`, how many episodes the human would have taken over, successes
among them: a success taken over is one that training can never count as autonomous.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from console.run.evaluation import evaluate
from graft_core.model.policy import GraftPolicy


def takeover_step(trace: list[str | None], takeover_after: int) -> tuple[int, str] | None:
    """(step, reason) at which a human waiting `takeover_after` consecutive troubled steps steps in: the step
    of the run's last troubled step, and the reason its first step gave. None if it never would."""
    run = 0
    for step, reason in enumerate(trace):
        run = run + 1 if reason is not None else 0
        if run == takeover_after:
            return step, trace[step - takeover_after + 1]
    return None


@dataclass
class TakeoverWatch:
    task: str
    succeeded: list[bool]
    traces: list[list[str | None]] = field(default_factory=list)  # per episode, per step: the trouble or None

    def summary(self, takeover_after: int) -> dict:
        """Takeovers over every episode and over the successful ones, with the reasons and the longest
        troubled run inside each success."""
        takeovers = [takeover_step(t, takeover_after) for t in self.traces]
        in_successes = [t for t, ok in zip(takeovers, self.succeeded, strict=True) if ok and t is not None]
        reasons: dict[str, int] = {}
        for _, reason in in_successes:
            reasons[reason] = reasons.get(reason, 0) + 1
        return {
            "takeover_after": takeover_after,
            "episodes": len(self.traces),
            "taken_over": sum(t is not None for t in takeovers),
            "successes": sum(self.succeeded),
            "successes_taken_over": len(in_successes),
            "reasons_in_successes": reasons,
            "longest_trouble_in_successes": [
                longest_run(trace) for trace, ok in zip(self.traces, self.succeeded, strict=True) if ok
            ],
        }


def longest_run(trace: list[str | None]) -> int:
    best = run = 0
    for reason in trace:
        run = run + 1 if reason is not None else 0
        best = max(best, run)
    return best


def _recorder() -> tuple[list[list[str | None]], object]:
    traces: list[list[str | None]] = []

    def watch(episode: int, env) -> None:
        if episode == len(traces):
            traces.append([])
        traces[episode].append(env.trouble_reason())

    return traces, watch


def watch_takeovers(policy: GraftPolicy, task: str, episodes: int, seed: int = 1_000_000) -> TakeoverWatch:
    """The frozen policy alone on `episodes` evaluation seeds, with the trouble recorded before every action."""
    traces, watch = _recorder()
    result = evaluate(policy, task, episodes, seed, watch=watch)
    return TakeoverWatch(task, result.succeeded, traces)


def watch_expert_takeovers(task: str, episodes: int, noise: float, seed: int = 1_000_000) -> TakeoverWatch:
    """The same for the scripted expert with action noise `noise` (state-only, nothing rendered)."""
    from sim.evaluate_experts import evaluate as evaluate_expert

    traces, watch = _recorder()
    result = evaluate_expert(task, episodes, noise, seed, watch=watch)
    return TakeoverWatch(task, result["succeeded"], traces)
