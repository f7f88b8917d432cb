"""The wire contract, as the server imports it. It is declared once, in :mod:`disk_client.protocol`
(the client's own light distribution, which the server depends on and which never imports the
server): the DISK settings (:class:`DiskConfig`), the summaries that seed a step, the rollout request
of both transports, the per-step, summary and error events and the gateway's other answers; and in
:mod:`disk_client.errors`, the one formatter of validation errors."""

from disk_client.errors import (MAX_ERROR_CHARS, MAX_INPUT_CHARS, MAX_PROBLEMS, bounded_message,
                                describe_validation_error, field_path, located)
from disk_client.protocol import (BRANCHES, MAX_BATCH, MAX_CONTEXT_FRAMES, MAX_DIFFUSION_STEPS, MAX_ID_CHARS,
                                  MAX_NAME_CHARS, MAX_POSE_ABS, MAX_ROLLOUT_STEPS, MAX_SEED, MAX_START_STEP,
                                  SCENARIO_FIELDS, STRICT, BranchSummary, CameraInfo, ClientContext, Count, DiskConfig,
                                  ErrorBody, ErrorDetail, ErrorEvent, Gate, Health, Policy, PoseValue, Ratio,
                                  Readiness, Reuse, RolloutBody, RolloutRequest, RolloutResult, ScenarioInfo,
                                  SeedState, StepEvent, StepTrace, SummaryEvent, WireModel,
                                  conflicting_scenario_fields, json_value_bound)

__all__ = [
    "MAX_ERROR_CHARS", "MAX_INPUT_CHARS", "MAX_PROBLEMS", "bounded_message", "describe_validation_error",
    "field_path", "located", "BRANCHES", "MAX_BATCH", "MAX_CONTEXT_FRAMES", "MAX_DIFFUSION_STEPS",
    "MAX_ID_CHARS", "MAX_NAME_CHARS", "MAX_POSE_ABS", "MAX_ROLLOUT_STEPS", "MAX_SEED", "MAX_START_STEP",
    "SCENARIO_FIELDS", "STRICT", "BranchSummary", "CameraInfo", "ClientContext", "Count", "DiskConfig",
    "ErrorBody", "ErrorDetail", "ErrorEvent", "Gate", "Health", "Policy", "PoseValue", "Ratio", "Readiness",
    "Reuse", "RolloutBody", "RolloutRequest", "RolloutResult", "ScenarioInfo", "SeedState", "StepEvent",
    "StepTrace", "SummaryEvent", "WireModel", "conflicting_scenario_fields", "json_value_bound",
]
