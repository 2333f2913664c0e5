"""Scale-out: units of work run in-process or as Ray tasks (:mod:`.executor`), folders as
values (:mod:`.folders`), the worker entry point (:mod:`.worker`) and ``fit-batch``
(:mod:`.batch`). Ray is optional: nothing here imports it until a Ray executor is made."""
from .executor import (Executor, InProcessExecutor, Outcome, RayExecutor, RayMissing, Shared, Task,
                       make_executor)

__all__ = ["Executor", "InProcessExecutor", "Outcome", "RayExecutor", "RayMissing", "Shared", "Task",
           "make_executor"]
