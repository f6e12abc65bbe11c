"""The one error hierarchy of CORAL, shared by the robot side and the registry.

Every error says what went wrong, carries the context needed to act on it, and
ends with how to fix it. Each class subclasses :class:`CoralError` *and* the
builtin a caller would naturally catch (``ValueError`` for bad input,
``LookupError`` for a missing thing, ``OSError`` for disk trouble, ...), so
callers that do not know CORAL still do the right thing.

The registry maps each error's ``code`` to its JSON error body
(``{"error": code, "detail": message, "field": field}``) and ``http_status``
to the response status.

::

    CoralError
    ├── FormatError (ValueError)                 an expert file is malformed   [400/422]
    │   ├── NotSafetensorsError                  not a safetensors file at all
    │   ├── HeaderLengthError                    header length larger than the file
    │   ├── HeaderTooLargeError                  header length over the bound
    │   ├── TruncatedFileError                   offsets point past the end
    │   ├── OverlappingTensorsError              two tensors share bytes
    │   ├── TensorSpecError                      dtype/shape/offsets inconsistent
    │   ├── UnpairedLoraError                    lora_A without lora_B or back
    │   ├── RankMismatchError                    mixed ranks, or rank != metadata
    │   ├── NonFiniteError                       NaN or Inf in a tensor
    │   ├── MetadataError                        metadata missing/malformed/disagreeing
    │   └── FileTooLargeError                    over the configured size limit  [413]
    ├── ExpertValidationError (ValueError)       an expert does not fit a model
    │   ├── BackboneMismatchError                trained on another backbone
    │   ├── TargetNotFoundError (LookupError)    a target names no module
    │   ├── UnsupportedLayerError (TypeError)    a target is not Linear/Conv1D
    │   └── ShapeMismatchError                   A/B shapes do not fit the layer
    ├── RoutingError (LookupError)               no expert for an instruction
    ├── RegistryError                            the registry said no
    │   ├── RegistryUnavailableError (ConnectionError)   could not reach it, or 503 after retries
    │   │   └── RegistryStorageFullError                 507: the registry's disk is full
    │   ├── AuthenticationError (PermissionError)        401: no/invalid token
    │   ├── PermissionDeniedError (PermissionError)      403: token lacks a scope
    │   ├── NotFoundError (LookupError)                  404
    │   └── ConflictError                                409
    ├── CacheError (OSError)                     the local cache
    │   ├── CacheBudgetError                     would not fit the byte budget
    │   ├── InsufficientDiskSpaceError           the disk is too full
    │   ├── IntegrityError                       bytes do not hash to their sha256
    │   │   └── UntrustedExpertError             no valid signature by a trusted team key
    │   └── OfflineError (ConnectionError)       offline and not in the cache
    ├── PolicyServerError (ConnectionError)      a policy server is unreachable, slow or failed
    ├── ClusterError (RuntimeError)              a Ray cluster is unreachable, or its workers failed
    └── ConfigError (ValueError)                 a CORAL_* setting is malformed
"""

from __future__ import annotations

from typing import Any


class CoralError(Exception):
    """Base of every CORAL error.

    ``code`` is a stable machine-readable name; ``field`` names the input at
    fault where there is one; ``fix`` is a sentence telling the user what to do.
    """

    code: str = "coral_error"
    http_status: int = 400
    default_fix: str = ""

    def __init__(
        self,
        message: str,
        *,
        field: str | None = None,
        fix: str | None = None,
        **context: Any,
    ) -> None:
        self.message = message
        self.field = field
        self.fix = fix if fix is not None else self.default_fix
        self.context = context
        super().__init__(self._render())

    def _render(self) -> str:
        text = self.message
        if self.fix:
            text = f"{text}\n  How to fix: {self.fix}"
        return text

    def __reduce__(self) -> Any:
        # Rebuilt from its parts when it crosses a process (worker pools, Ray): the default,
        # ``cls(*args)``, would take the rendered text for the message and append the fix twice.
        return (_rebuild_error, (type(self), self.__dict__.copy()))

    def to_dict(self) -> dict[str, Any]:
        """The registry's JSON error body."""
        detail = self.message if not self.fix else f"{self.message} How to fix: {self.fix}"
        return {"error": self.code, "detail": detail, "field": self.field}


def _rebuild_error(cls: type[CoralError], state: dict[str, Any]) -> CoralError:
    err = cls.__new__(cls)
    err.__dict__.update(state)
    Exception.__init__(err, err._render())
    return err


# --------------------------------------------------------------------------- format
class FormatError(CoralError, ValueError):
    code = "invalid_expert_file"
    http_status = 422
    default_fix = (
        "Write the file with `manager.save_expert` or `coral import`, which produce "
        "the CORAL expert format (see README, 'The expert file format')."
    )


class NotSafetensorsError(FormatError):
    code = "not_safetensors"
    default_fix = "Upload a .safetensors file (8-byte header length, JSON header, tensor bytes)."


class HeaderLengthError(NotSafetensorsError):
    code = "header_length_exceeds_file"


class HeaderTooLargeError(FormatError):
    code = "header_too_large"


class TruncatedFileError(FormatError):
    code = "truncated_file"
    default_fix = "The file was cut short: copy or download it again and check its size."


class OverlappingTensorsError(FormatError):
    code = "overlapping_tensors"


class TensorSpecError(FormatError):
    code = "invalid_tensor"


class UnpairedLoraError(FormatError):
    code = "unpaired_lora"
    default_fix = "Every '<module>.lora_A' needs a '<module>.lora_B' of the same module, and back."


class RankMismatchError(FormatError):
    code = "rank_mismatch"
    default_fix = "All LoRA pairs of one expert must share one rank r, equal to the declared rank."


class NonFiniteError(FormatError):
    code = "non_finite"
    default_fix = "The training run diverged or the file is corrupt: export a checkpoint with finite weights."


class MetadataError(FormatError):
    code = "invalid_metadata"
    default_fix = "Make the metadata agree with the file's tensors, or leave the field out so it is read from the file."


class FileTooLargeError(FormatError):
    code = "file_too_large"
    http_status = 413
    default_fix = "Raise CORAL_MAX_UPLOAD_BYTES on the registry, or reduce the expert (lower rank, fewer targets)."


# --------------------------------------------------------------------------- merge
class ExpertValidationError(CoralError, ValueError):
    code = "expert_incompatible"
    http_status = 422
    default_fix = (
        "Use an expert trained on this backbone (check `coral backbone-hash` against the expert's backbone_hash)."
    )


class BackboneMismatchError(ExpertValidationError):
    code = "backbone_mismatch"


class TargetNotFoundError(ExpertValidationError, LookupError):
    code = "target_not_found"
    default_fix = (
        "Target modules are named by their path in model.named_modules(); "
        "check the expert was trained on this architecture."
    )


class UnsupportedLayerError(ExpertValidationError, TypeError):
    code = "unsupported_layer"
    default_fix = "LoRA targets must be torch.nn.Linear or transformers' Conv1D layers."


class ShapeMismatchError(ExpertValidationError):
    code = "shape_mismatch"


# --------------------------------------------------------------------------- routing
class RoutingError(CoralError, LookupError):
    code = "no_route"
    http_status = 404
    default_fix = "Add an expert for this task, rephrase the instruction, or lower the router's threshold."


# --------------------------------------------------------------------------- registry client
class RegistryError(CoralError):
    code = "registry_error"
    http_status = 502

    def __init__(self, message: str, *, status_code: int | None = None, **kwargs: Any) -> None:
        self.status_code = status_code
        super().__init__(message, **kwargs)


class RegistryUnavailableError(RegistryError, ConnectionError):
    code = "registry_unavailable"
    http_status = 503
    default_fix = "Check CORAL_REGISTRY_URL and the network, or set CORAL_OFFLINE=1 to use the local cache only."


class RegistryStorageFullError(RegistryUnavailableError):
    # A RegistryUnavailableError: what a robot or an evaluation job does with it is the same
    # (keep the result for later, run from the cache), but clients do not retry it at once.
    code = "insufficient_storage"
    http_status = 507
    default_fix = (
        "The registry's disk is full and nothing was stored: ask its operator to free space "
        "(`coral gc`, `coral fsck`, purging old experts), then send the same request again."
    )


class AuthenticationError(RegistryError, PermissionError):
    code = "unauthorized"
    http_status = 401
    default_fix = (
        "Pass a token with `Authorization: Bearer <token>` (CORAL_TOKEN); create one with `coral token create`."
    )


class PermissionDeniedError(RegistryError, PermissionError):
    code = "forbidden"
    http_status = 403
    default_fix = "Use a token with the needed scope: `coral token create --name N --scope write|admin`."


class NotFoundError(RegistryError, LookupError):
    code = "not_found"
    http_status = 404
    default_fix = "Check the id or hash; `coral ls` lists what the registry holds."


class ConflictError(RegistryError):
    code = "conflict"
    http_status = 409


# --------------------------------------------------------------------------- cache
class CacheError(CoralError, OSError):
    code = "cache_error"
    http_status = 507


class CacheBudgetError(CacheError):
    code = "cache_budget_exceeded"
    default_fix = "Raise CORAL_CACHE_BUDGET, unpin experts (`coral-pull rm`), or `coral-pull prune`."


class InsufficientDiskSpaceError(CacheError):
    code = "insufficient_disk_space"
    default_fix = "Free disk space or point CORAL_CACHE_DIR at a larger disk."


class IntegrityError(CacheError):
    code = "integrity_error"
    default_fix = "The bytes were corrupted in transit or on disk; fetch again (`coral-pull verify` repairs the cache)."


class UntrustedExpertError(IntegrityError):
    # An IntegrityError: the robot treats an expert it cannot authenticate like bytes that do not hash
    # right (coral-pull exit 5; nothing is merged, nothing is fetched as usable).
    code = "untrusted_expert"
    default_fix = (
        "The robot trusts only experts a team key approved (CORAL_TRUSTED_KEYS). Promote the expert with "
        "that key (`coral channel promote ID --channel NAME --key TEAM.key`), or add the signer's .pub file "
        "to CORAL_TRUSTED_KEYS if that key is one of the team's. Until then the robot runs the base model."
    )


class OfflineError(CacheError, ConnectionError):
    code = "offline_cache_miss"
    default_fix = "Connect to the registry once to fetch it, or `coral-pull sync` before going offline."


# --------------------------------------------------------------------------- policy server
class PolicyServerError(CoralError, ConnectionError):
    code = "policy_server_error"
    http_status = 502
    default_fix = (
        "Check that the policy server runs at that ws:// address (`coral-eval serve-policy`) and answers in time."
    )


# --------------------------------------------------------------------------- evaluation cluster
class ClusterError(CoralError, RuntimeError):
    code = "cluster_error"
    http_status = 502
    default_fix = (
        "Check the cluster (`ray status` on a node) and the address given to --ray; a rerun gives the same result."
    )


# --------------------------------------------------------------------------- config
class ConfigError(CoralError, ValueError):
    code = "invalid_config"
    default_fix = "Fix the CORAL_* environment variable named above."
