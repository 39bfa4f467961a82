"""The workflow routes: the workflows a run can start."""

from __future__ import annotations

from fastapi import APIRouter

from labpour.core.app import problem_responses
from labpour.core.contracts.orchestrator import (
    WorkflowInfo,
    WorkflowList,
    WorkflowStep,
)
from labpour.orchestrator.api.routes import found_or_404
from labpour.orchestrator.workflows import WORKFLOWS, Workflow

router = APIRouter()


def workflow_info(wf: Workflow) -> WorkflowInfo:
    return WorkflowInfo(
        id=wf.id,
        name=wf.name,
        description=wf.description,
        parameters=wf.parameters,
        parameter_schema=wf.parameter_model.model_json_schema(),
        flask_requirements=[c.describe() for c in wf.flask_requirements],
        modules=list(wf.modules),
        steps=[
            WorkflowStep(
                id=s.id,
                module=s.module,
                kind=s.kind,
                description=s.description,
                preconditions=[c.describe() for c in s.preconditions],
                effects=[e.describe() for e in s.effects],
                safe_point=s.safe_point,
            )
            for s in wf.steps({})
        ],
    )


# ---- workflows -------------------------------------------------------------------------------------------


@router.get("/workflows", response_model=WorkflowList, tags=["workflows"], summary="The workflows a run can start")
def list_workflows() -> WorkflowList:
    return WorkflowList(workflows=[workflow_info(w) for w in WORKFLOWS.values()])


@router.get("/workflows/{workflow_id}", response_model=WorkflowInfo, tags=["workflows"], responses=problem_responses(404))
def get_workflow(workflow_id: str) -> WorkflowInfo:
    return workflow_info(found_or_404(WORKFLOWS.get(workflow_id), f"No workflow {workflow_id!r}", field="path.workflow_id"))
