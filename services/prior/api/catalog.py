"""``GET /v1/models`` and ``GET /v1/tasks[/{name}]``: what the server can sample."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic_core import to_jsonable_python

from protos.api_prior import (
    ModelList,
    TaskInfo,
    TaskList,
)
from services.common.settings import public_path
from services.prior.api.deps import RegistryDep, SettingsDep
from services.prior.tasks import TASKS, TaskTemplate

__all__ = ["router"]


router = APIRouter()


@router.get("/models", response_model=ModelList, tags=["models"])
def list_models(registry: RegistryDep, settings: SettingsDep) -> ModelList:
    """Registered checkpoints; the first is the default (paths relative, ``ModelInfo.path``)."""
    infos = registry.info()
    return ModelList(models=[m.model_copy(update={"path": public_path(settings, m.path)}) for m in infos])


def _task_info(t: TaskTemplate) -> TaskInfo:
    return TaskInfo(
        name=t.name,
        text=t.text,
        num_frames=t.num_frames,
        min_num_frames=t.min_num_frames,
        pre_filters=list(t.pre_filters),
        filters=list(t.filters),
        config=to_jsonable_python(t),
    )


@router.get("/tasks", response_model=TaskList, tags=["tasks"])
def list_tasks() -> TaskList:
    """The eight task templates with their prompts, lengths and filters."""
    return TaskList(tasks=[_task_info(t) for t in TASKS.values()])


@router.get("/tasks/{name}", response_model=TaskInfo, tags=["tasks"])
def get_task_info(name: str) -> TaskInfo:
    """One task template."""
    if name not in TASKS:
        raise HTTPException(
            404, {"message": f"no task {name!r}; known: {', '.join(TASKS)}", "code": "not_found"}
        )
    return _task_info(TASKS[name])
