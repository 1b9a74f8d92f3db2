"""pipeline.yaml's schema: the pydantic models that validate a pipeline file and describe it
(`doughbuild schema`).

Imported only to validate a file's data that was not validated before (config.load keeps
what validation made, by the file's bytes: speccache.py) and for the JSON schema: building
these models and validating with them took 0.1-0.2 s of every command. The engine reads
config.py's plain records, made from what these models dump; a test checks that both have
the same fields.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .config import FIELD_RE, SpecError, format_validation_error



class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SourceSpec(_Strict):
    """Files discovered by a glob pattern with named fields, relative to the pipeline file."""

    glob: str = Field(description="Pattern like 'recordings/{session}/{episode}/*.bag'. "
                      "{episode} is required; {session} and {state} are optional.")

    @field_validator("glob")
    @classmethod
    def _needs_episode(cls, v: str) -> str:
        names = FIELD_RE.findall(v)
        if "episode" not in names:
            raise ValueError("the pattern must contain the field {episode}")
        unknown = set(names) - {"session", "episode", "state"}
        if unknown:
            raise ValueError(f"unknown field(s) {sorted(unknown)}; allowed: session, episode, state")
        if len(names) != len(set(names)):
            raise ValueError("each field may appear only once")
        return v


class SessionsSpec(_Strict):
    """Per-session inputs. Each pattern is formatted with {session} and then globbed."""

    inputs: dict[str, str] = Field(default_factory=dict,
                                   description="name -> pattern, e.g. calibration: 'calibration/{session}/*.yaml'")


class ViewSpec(_Strict):
    """How reviewer tools (`inspect`, `report`) show a stage's artifacts; presentation only,
    not part of any key. The engine knows the array conventions, not the stages."""

    kind: Literal["cloud", "cameras", "mesh", "width", "skew", "calibration"] = Field(description=(
        "cloud: `points` top and side views; cameras: the same coloured by `camera`; mesh: `vertices`/`faces`; "
        "width: a finger-width trace (`width_t`, `width`, `grasp_start`, `grasp_end`, `times`); "
        "skew: the `skew` metric per state; calibration: the `per_camera` metrics table"))
    without: list[str] = Field(default_factory=list, description=(
        "cameras: also show the stage re-run with these optional inputs left out (merge without calibrate: "
        "the hand-eye poses)"))
    thumbnail: bool = Field(default=False, description="report: a thumbnail of this stage per state")


class StageSpec(_Strict):
    function: str = Field(description="'module:function', e.g. 'stages.crop:crop'")
    partition: Literal["session", "episode", "state", "dataset"] = Field(
        description="The partition level this stage runs at.")
    inputs: dict[str, str] = Field(default_factory=dict, description=(
        "argument name -> 'STAGE' (another stage's output; 'STAGE#attrs' for its metrics only, "
        "'STAGE#arrays' for its arrays only), 'source.NAME' or 'session.NAME'"))
    params: dict[str, Any] = Field(default_factory=dict, description="Validated by the stage's parameter model.")
    states_from: str | None = Field(default=None, description=(
        "For partition: state. A stage whose output attrs list 'partitions', or 'source.NAME' whose "
        "pattern has a {state} field."))
    version: str | None = Field(default=None, description=(
        "Explicit code version. When set, the code digest is this string and source edits are ignored."))
    view: ViewSpec | None = Field(default=None, description="How `inspect` and `report` show this stage.")

    @field_validator("inputs")
    @classmethod
    def _views(cls, inputs: dict[str, str]) -> dict[str, str]:
        for arg, ref in inputs.items():
            name, sep, view = ref.partition("#")
            if sep and (view not in ("attrs", "arrays") or "." in name):
                raise ValueError(f"input {arg}: '{ref}': a stage input may end in #attrs or #arrays, nothing else")
        return inputs


class OverrideSpec(_Strict):
    match: str = Field(description="Episode glob ('s00_e01*') or EPISODE/STATE glob ('s00_e010/2').")
    set: dict[str, Any] = Field(description="'STAGE.PARAM' (dotted for nested fields) -> value")
    reason: str | None = None


class PipelineSpec(_Strict):
    version: Literal[1] = 1
    store: str = Field(default="artifacts/store.zarr", description="Store path, relative to the pipeline file.")
    pythonpath: list[str] = Field(default_factory=list,
                                  description="Folders (relative to the pipeline file) added to sys.path for stage modules.")
    shared: dict[str, Any] = Field(default_factory=dict,
                                   description="Free-form; a place for YAML anchors. The engine does not read it.")
    sources: dict[str, SourceSpec]
    sessions: SessionsSpec = Field(default_factory=SessionsSpec)
    stages: dict[str, StageSpec]
    overrides: list[OverrideSpec] = Field(default_factory=list)




def validate(data: Any, path: Path, lines: dict[tuple, int]) -> tuple[dict, dict]:
    """(the validated data, the same as JSON data) of a pipeline file's parsed YAML, as
    PipelineSpec dumps it; a SpecError naming file, line and field otherwise."""
    try:
        spec = PipelineSpec.model_validate(data)
    except ValidationError as e:
        raise SpecError(format_validation_error(e, path, lines)) from None
    return spec.model_dump(), spec.model_dump(mode="json")


def json_schema(pipeline=None) -> dict:
    """The schema of pipeline.yaml; given a pipeline (config.Pipeline), each of its stages'
    `params` is described by that stage's own parameter model."""
    schema = PipelineSpec.model_json_schema()
    if pipeline is None:
        return schema
    from .stageapi import StageLoadError, describe

    defs = schema.setdefault("$defs", {})
    stages = {}
    for name, st in pipeline.spec.stages.items():
        try:
            model = describe(st.function).params_model
        except StageLoadError:
            model = None
        if model is None:
            continue
        sub = model.model_json_schema(ref_template="#/$defs/{model}")
        defs.update(sub.pop("$defs", {}))
        defs[f"params_{name}"] = sub
        stages[name] = {"allOf": [{"$ref": "#/$defs/StageSpec"}],
                        "properties": {"params": {"$ref": f"#/$defs/params_{name}"}}}
    schema["properties"]["stages"]["properties"] = stages
    return schema
