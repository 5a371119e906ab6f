"""Which schedule drives which agent's clipping threshold: ``MARLTrainer(schedule=...)`` read
into one schedule per agent (``per_agent``) or one for the team."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from ppobr.schedules import EpsilonSchedule, as_schedule

__all__ = ["SchedulesArg", "build_schedules"]

SchedulesArg = (float | EpsilonSchedule | Sequence[EpsilonSchedule] | Mapping[str, EpsilonSchedule]
                | Callable[[], EpsilonSchedule] | None)


def build_schedules(cfg: Any, agents: Sequence[str], schedule: SchedulesArg) -> list[EpsilonSchedule]:
    """One schedule per agent with ``cfg.per_agent``, else one: from the config (``schedule``
    None), a float, one schedule, a ``{agent: schedule}`` mapping, a sequence in agent order, or
    a zero-argument factory called once per threshold."""
    n = len(agents) if cfg.per_agent else 1
    if schedule is None:
        return [cfg.build_schedule() for _ in range(n)]
    if isinstance(schedule, (int, float)) and not isinstance(schedule, bool):
        return [as_schedule(float(schedule)) for _ in range(n)]
    if isinstance(schedule, type) or (callable(schedule) and not isinstance(schedule, EpsilonSchedule)):
        # a factory: a schedule class (which the runtime protocol check would take for an
        # instance) or any zero-argument callable, called once per threshold
        made = [schedule() for _ in range(n)]
        if len({id(s) for s in made}) != n:
            raise ValueError("the schedule factory returned the same object twice; it must build a "
                             "new one per call")
        return [as_schedule(s) for s in made]
    if isinstance(schedule, EpsilonSchedule):
        if n != 1:
            raise ValueError("one schedule object cannot follow every agent's own signals: with "
                             "per_agent=True pass one per agent (a list, a {agent: schedule} dict) "
                             "or a factory, or set per_agent=False")
        return [schedule]
    if isinstance(schedule, Mapping):
        missing = [a for a in agents if a not in schedule]
        if n == 1 or missing:
            raise ValueError(f"a schedule mapping needs per_agent=True and one entry per agent "
                             f"of {list(agents)} (missing {missing})")
        return [as_schedule(schedule[a]) for a in agents]
    items = list(schedule)
    if len(items) != n:
        raise ValueError(f"got {len(items)} schedules for {n} threshold(s) "
                         f"({'one per agent' if cfg.per_agent else 'one shared'})")
    return [as_schedule(s) for s in items]
