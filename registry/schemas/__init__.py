"""API schemas per entity: ``Create`` (input), ``Update``, ``Public`` (output), ``List`` ``{data, count, next}``.

One module per entity (``backbones``, ``experts``, ``evaluations``, ``tokens``, ``stats``, ``health``,
``signatures``, ``gates``, ``channels``); what they share (validated types, the body config, the list
page, the error body) is in ``common``. Everything is importable from here: ``from registry.schemas import X``.

Field names are part of the interface robots and other services rely on: change them only
together with ``manager.client``.
"""

from registry.schemas.backbones import (
    BACKBONE_NAME_PATTERN,
    BackboneBudgetUpdate,
    BackboneCreate,
    BackboneList,
    BackbonePublic,
)
from registry.schemas.channels import (
    CHANNEL_NAME_PATTERN,
    ChannelCheck,
    ChannelEntryPublic,
    ChannelEventList,
    ChannelEventPublic,
    ChannelList,
    ChannelMove,
    ChannelMovePublic,
    ChannelName,
    ChannelRollback,
    ChannelSet,
    ChannelStatePublic,
    ExpertRef,
    Reason,
)
from registry.schemas.common import (
    API_PREFIX,
    BODY_CONFIG,
    JSON_SAFE_INT_MAX,
    NAME_RE,
    SHA256_INPUT_PATTERN,
    SHA256_PATTERN,
    Count,
    ErrorPublic,
    ListPage,
    Sha256,
    WholeNumber,
)
from registry.schemas.evaluations import MAX_DETAILS_CHARS, EvaluationCreate, EvaluationList, EvaluationPublic
from registry.schemas.experts import (
    MAX_TAGS,
    TAG_RE,
    ExpertList,
    ExpertPublic,
    ExpertSort,
    ExpertUploadMetadata,
    expert_page_json,
)
from registry.schemas.gates import GatePolicyIn, GatePublic, GateReportPublic, GateRulePublic
from registry.schemas.health import HealthPublic
from registry.schemas.signatures import SignatureIn, SignatureList, SignaturePublic
from registry.schemas.stats import BackboneStats, StatsPublic
from registry.schemas.tokens import Scope, TokenCreate, TokenCreated, TokenList, TokenPublic

__all__ = [
    "API_PREFIX",
    "BACKBONE_NAME_PATTERN",
    "BODY_CONFIG",
    "CHANNEL_NAME_PATTERN",
    "JSON_SAFE_INT_MAX",
    "MAX_DETAILS_CHARS",
    "MAX_TAGS",
    "NAME_RE",
    "SHA256_INPUT_PATTERN",
    "SHA256_PATTERN",
    "TAG_RE",
    "BackboneBudgetUpdate",
    "BackboneCreate",
    "BackboneList",
    "BackbonePublic",
    "BackboneStats",
    "ChannelCheck",
    "ChannelEntryPublic",
    "ChannelEventList",
    "ChannelEventPublic",
    "ChannelList",
    "ChannelMove",
    "ChannelMovePublic",
    "ChannelName",
    "ChannelRollback",
    "ChannelSet",
    "ChannelStatePublic",
    "Count",
    "ErrorPublic",
    "EvaluationCreate",
    "EvaluationList",
    "EvaluationPublic",
    "ExpertList",
    "ExpertPublic",
    "ExpertRef",
    "ExpertSort",
    "ExpertUploadMetadata",
    "GatePolicyIn",
    "GatePublic",
    "GateReportPublic",
    "GateRulePublic",
    "HealthPublic",
    "ListPage",
    "Reason",
    "Scope",
    "Sha256",
    "SignatureIn",
    "SignatureList",
    "SignaturePublic",
    "StatsPublic",
    "TokenCreate",
    "TokenCreated",
    "TokenList",
    "TokenPublic",
    "WholeNumber",
    "expert_page_json",
]
