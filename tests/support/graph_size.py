"""What the scheduler holds for each task: a scheduler plugin that records the pickled
size of every task's run spec (function and arguments) as graphs arrive."""

from __future__ import annotations

from typing import Any

from distributed.diagnostics.plugin import SchedulerPlugin
from distributed.protocol.pickle import dumps

NAME = "matacq-task-spec-sizes"


class TaskSpecSizes(SchedulerPlugin):
    name = NAME

    def __init__(self) -> None:
        self.sizes: dict[str, int] = {}

    def update_graph(self, scheduler: Any, *, tasks: list[Any], **kwargs: Any) -> None:
        for key in tasks:
            ts = scheduler.tasks.get(key)
            if ts is not None and ts.run_spec is not None:
                self.sizes[str(key)] = len(dumps(ts.run_spec))


def spec_sizes(dask_scheduler: Any) -> dict[str, int]:
    """``{task key: bytes}`` recorded so far (run with ``client.run_on_scheduler``)."""
    plugin = dask_scheduler.plugins.get(NAME)
    return dict(plugin.sizes) if plugin is not None else {}
