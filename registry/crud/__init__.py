"""Small keyword-only query functions over the catalog; routes, the CLI and the dashboard share them.

One module per resource (``backbones``, ``experts``, ``evaluations``, ``tokens``, ``stats``)
and ``pages`` for the limit bound and keyset cursors every list shares. They flush but never
commit: the caller owns the transaction (an upload commits only after its blob is durable).
Missing things raise :class:`manager.errors.NotFoundError`, clashes
:class:`~manager.errors.ConflictError`. Callers use them as ``crud.<name>``.
"""

from registry.crud.backbones import create_backbone, get_backbone, list_backbones, set_backbone_budget
from registry.crud.evaluations import create_evaluation, find_evaluation_by_job, list_evaluations, same_evaluation
from registry.crud.experts import (
    EXPERT_COLUMNS,
    ExpertFilters,
    count_experts,
    create_expert,
    delete_expert,
    expert_conditions,
    find_expert_by_content,
    get_expert,
    list_expert_rows,
    list_experts,
    next_version,
    referenced_blobs,
    yank_expert,
)
from registry.crud.pages import DEFAULT_LIMIT, MAX_LIMIT, check_limit, decode_cursor, encode_cursor
from registry.crud.stats import BackboneUsage, LibraryStats, backbone_usage, library_stats
from registry.crud.tokens import create_token, list_tokens, revoke_token

__all__ = [
    "DEFAULT_LIMIT",
    "EXPERT_COLUMNS",
    "MAX_LIMIT",
    "BackboneUsage",
    "ExpertFilters",
    "LibraryStats",
    "backbone_usage",
    "check_limit",
    "count_experts",
    "create_backbone",
    "create_evaluation",
    "create_expert",
    "create_token",
    "decode_cursor",
    "delete_expert",
    "encode_cursor",
    "expert_conditions",
    "find_evaluation_by_job",
    "find_expert_by_content",
    "get_backbone",
    "get_expert",
    "library_stats",
    "list_backbones",
    "list_evaluations",
    "list_expert_rows",
    "list_experts",
    "list_tokens",
    "next_version",
    "referenced_blobs",
    "revoke_token",
    "same_evaluation",
    "set_backbone_budget",
    "yank_expert",
]
