"""Every float a request of any service takes is finite and bounded in its schema.

Walks the pydantic core schema of every request body and query parameter of the four services'
routes (nested models, lists, tuples, unions, defaults, definitions): each ``float`` must refuse
``inf``/``NaN`` (its own ``allow_inf_nan=False`` or its model's config) and carry a lower and an
upper bound. Free-form JSON objects (``dict[str, Any]``) are validated by the typed models they
are parsed into later (format options, retargeting overrides, filter parameters) and are
``FiniteJsonObject`` where nothing else checks them.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi import APIRouter
from fastapi.routing import APIRoute
from pydantic import TypeAdapter

from protos.api import FiniteJsonObject, non_finite_key
from services.prior.api.app import router as prior_router
from services.prior.api.web import robot_router
from services.retarget.app import router as retarget_router
from services.retarget.formats import FormatOptions
from services.robot_gateway.app import control, policies, status
from services.trainer.app import router as trainer_router

ROUTERS: dict[str, list[APIRouter]] = {
    "retarget": [retarget_router],
    "prior": [prior_router, robot_router],
    "trainer": [trainer_router],
    "gateway": [policies, control, status],
}

EXTRA_MODELS: dict[str, Any] = {"FormatOptions": FormatOptions}
"""Models a request's free-form object is parsed into on submit (``sources[].options``)."""


def _inputs() -> Iterator[tuple[str, Any]]:
    for service, routers in ROUTERS.items():
        for router in routers:
            for route in router.routes:
                assert isinstance(route, APIRoute)
                label = f"{service} {','.join(sorted(route.methods or ()))} {route.path}"
                if route.body_field is not None:
                    yield f"{label} body", route.body_field.field_info.annotation
                for param in route.dependant.query_params:
                    yield f"{label} query {param.name}", param.field_info.annotation
    yield from EXTRA_MODELS.items()


def _floats(
    schema: Any, config: dict[str, Any], defs: dict[str, Any], seen: set[str], where: str
) -> Iterator:
    """``(where, float schema, effective allow_inf_nan)`` for every float in a core schema."""
    if isinstance(schema, list):
        for i, item in enumerate(schema):
            yield from _floats(item, config, defs, seen, f"{where}[{i}]")
        return
    if not isinstance(schema, dict):
        return
    for definition in schema.get("definitions", []) if schema.get("type") == "definitions" else []:
        defs[definition["ref"]] = definition
    kind = schema.get("type")
    if kind == "definition-ref":
        ref = schema["schema_ref"]
        if ref not in seen:
            seen.add(ref)
            yield from _floats(defs[ref], config, defs, seen, where)
        return
    if kind == "model":
        config = {**config, **schema.get("config", {})}
        where = f"{where}:{schema['cls'].__name__}"
    if kind == "float":
        yield where, schema, schema.get("allow_inf_nan", config.get("allow_inf_nan", True))
        return
    for key, value in schema.items():
        if kind is not None and key in _NOT_SCHEMAS:  # a schema node's own data, not a field name
            continue
        yield from _floats(value, config, defs, seen, f"{where}.{key}" if key == "fields" else where)


_NOT_SCHEMAS = frozenset({"definitions", "cls", "config", "metadata", "serialization", "ref", "default"})

INPUTS = list(_inputs())


def test_every_service_has_request_inputs() -> None:
    labels = " ".join(label for label, _ in INPUTS)
    for service in ROUTERS:
        assert f"{service} POST" in labels


@pytest.mark.parametrize(("label", "annotation"), INPUTS, ids=[label for label, _ in INPUTS])
def test_request_floats_are_finite_and_bounded(label: str, annotation: Any) -> None:
    core = TypeAdapter(annotation).core_schema
    bad = []
    for where, schema, allow_inf_nan in _floats(core, {}, {}, set(), label):
        lower = "ge" in schema or "gt" in schema
        upper = "le" in schema or "lt" in schema
        if allow_inf_nan or not (lower and upper):
            bad.append(f"{where}: allow_inf_nan={allow_inf_nan}, lower={lower}, upper={upper}")
    assert not bad, "\n".join(bad)


def test_finite_json_object_names_the_key() -> None:
    adapter = TypeAdapter(FiniteJsonObject)
    assert adapter.validate_python({"a": [1.0, {"b": 2}]}) == {"a": [1.0, {"b": 2}]}
    with pytest.raises(ValueError, match=r"a\.1\.b must be a finite number"):
        adapter.validate_python({"a": [1.0, {"b": float("inf")}]})
    assert non_finite_key({"x": [0.0, float("nan")]}) == "x.1"
    assert non_finite_key([1, "inf", None]) is None


def test_the_walk_sees_nested_unbounded_floats() -> None:
    from pydantic import BaseModel, Field

    class Inner(BaseModel):
        x: float = Field(ge=0, le=1)
        y: list[tuple[float, float]] = []

    class Outer(BaseModel):
        metadata: Inner | None = None

    found = [(w, dict(s), a) for w, s, a in _floats(TypeAdapter(Outer).core_schema, {}, {}, set(), "t")]
    assert len(found) == 3 and all(allow for _, _, allow in found)
    assert sum("ge" in s and "le" in s for _, s, _ in found) == 1
