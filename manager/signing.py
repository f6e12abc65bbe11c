"""Team keys and the approvals they sign: what makes a robot trust an expert, whoever served it.

A promotion (``coral channel promote ID --channel NAME --key TEAM.key``) signs, on the admin's
machine, a small canonical JSON payload naming exactly what it approves::

    {"backbone_hash":"<64 hex>","channel":"stable","format":"coral-approval/1",
     "sha256":"<64 hex of the expert file>","signed_at":"2026-05-01T12:00:00Z",
     "task":"<normalized task instruction>"}

(sorted keys, no spaces, ASCII; :func:`approval_payload`). The signature is Ed25519 (RFC 8032,
the ``cryptography`` package) over those bytes. The registry stores the payload, the signature
and the signer's public key and serves them with the expert and with the channel state; it never
holds a private key, so whoever controls the registry or its bucket cannot sign.

A robot configured with trusted public keys (``CORAL_TRUSTED_KEYS``) accepts an expert only if
some served signature (:func:`check_expert`)

* is by one of those keys (matched by the key's bytes, not by a name the server sends),
* verifies over the payload bytes, and the payload is in canonical form,
* names the expert's sha256, the robot's backbone and the expert's task (and, when the robot
  follows a channel, that channel),

and the cache then checks the downloaded file against that very sha256. So a tampered blob fails
the hash, a catalog row edited to match a tampered blob fails the signature, and an expert no team
key approved has no signature that passes. What a signature cannot prevent: a compromised registry
serving an *older* approved expert of the same task and channel (a rollback it was not asked for);
``signed_at`` is in the payload so robots and auditors can see how old an approval is.

Key files (``coral key create NAME``): ``NAME.key``, the private key as unencrypted PKCS#8 PEM,
mode 0600; ``NAME.pub``, the public key as SubjectPublicKeyInfo PEM, for robots. A key's id is the
first 16 hex digits of the sha256 of its 32 raw public bytes.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from manager.errors import ConfigError, UntrustedExpertError
from manager.text import normalize_instruction

PAYLOAD_FORMAT = "coral-approval/1"
_PAYLOAD_KEYS = frozenset({"backbone_hash", "channel", "format", "sha256", "signed_at", "task"})
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
#: Channel names: lowercase, no separators a path or a shell would read.
CHANNEL_RE = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")
_KEY_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")
_TIME_FORMAT = "%Y-%m-%dT%H:%M:%SZ"


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text: str, *, what: str, length: int) -> bytes:
    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise ValueError(f"{what} is not base64") from None
    if len(raw) != length:
        raise ValueError(f"{what} is {len(raw)} bytes, not {length}")
    return raw


def key_id_of(raw_public: bytes) -> str:
    """The short, stable name of a public key: 16 hex digits of the sha256 of its raw bytes."""
    return hashlib.sha256(raw_public).hexdigest()[:16]


def format_time(when: datetime) -> str:
    return when.astimezone(timezone.utc).strftime(_TIME_FORMAT)


def parse_time(text: str) -> datetime:
    return datetime.strptime(text, _TIME_FORMAT).replace(tzinfo=timezone.utc)


# --------------------------------------------------------------------------- keys
@dataclass(frozen=True)
class PublicKey:
    """A trusted (or presented) Ed25519 public key."""

    raw: bytes
    source: str = ""

    @property
    def key_id(self) -> str:
        return key_id_of(self.raw)

    @property
    def b64(self) -> str:
        return _b64(self.raw)

    def verify(self, signature: bytes, data: bytes) -> bool:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        try:
            Ed25519PublicKey.from_public_bytes(self.raw).verify(signature, data)
        except (InvalidSignature, ValueError):  # ValueError: 32 bytes that are no key at all
            return False
        return True

    def pem(self) -> bytes:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        return Ed25519PublicKey.from_public_bytes(self.raw).public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )

    @classmethod
    def from_b64(cls, text: str) -> PublicKey:
        return cls(_unb64(text, what="public_key", length=32))


@dataclass(frozen=True)
class SigningKey:
    """A team's private key, loaded from its ``.key`` file."""

    private: Any  # cryptography's Ed25519PrivateKey
    path: Path

    @property
    def public(self) -> PublicKey:
        from cryptography.hazmat.primitives import serialization

        raw = self.private.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        return PublicKey(raw, str(self.path))

    def sign(self, payload: str) -> Signature:
        signature = self.private.sign(payload.encode("ascii"))
        pub = self.public
        return Signature(key_id=pub.key_id, public_key=pub.b64, payload=payload, signature=_b64(signature))


@dataclass(frozen=True)
class KeyFiles:
    private_path: Path
    public_path: Path
    key_id: str


def create_key(name: str, out_dir: str | os.PathLike[str] = ".") -> KeyFiles:
    """Write ``NAME.key`` (mode 0600, never over an existing file) and ``NAME.pub`` into ``out_dir``."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    if not _KEY_NAME_RE.match(name):
        raise ConfigError(
            f"key name {name!r} is not usable as a file name",
            field="NAME",
            fix="Use letters, digits, '.', '_' or '-' (e.g. `coral key create team-2026`).",
        )
    out = Path(out_dir).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    private_path, public_path = out / f"{name}.key", out / f"{name}.pub"
    for path in (private_path, public_path):
        if path.exists():
            raise ConfigError(
                f"{path} already exists; a key is never overwritten",
                field="NAME",
                fix="Pick another name or --out folder, or delete the old files if that key is retired.",
            )
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    # O_EXCL with the mode given at creation: the private key is never readable by others, not even briefly.
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(pem)
        fh.flush()
        os.fsync(fh.fileno())
    os.chmod(private_path, 0o600)  # the umask may have narrowed it further; never wider
    signing = SigningKey(key, private_path)
    public_path.write_bytes(signing.public.pem())
    return KeyFiles(private_path, public_path, signing.public.key_id)


def load_signing_key(path: str | os.PathLike[str]) -> SigningKey:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    p = Path(path).expanduser()
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(
            f"cannot read the key file {p}: {exc.strerror or exc}",
            field="--key",
            fix="Pass the .key file `coral key create NAME` wrote.",
        ) from None
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ConfigError(
            f"{p} is not an unencrypted PEM private key ({exc})",
            field="--key",
            fix="Pass the NAME.key file of `coral key create` (not the .pub).",
        ) from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(
            f"{p} holds a {type(key).__name__}, not an Ed25519 key",
            field="--key",
            fix="Create a team key with `coral key create NAME`.",
        )
    return SigningKey(key, p)


def load_public_key(path: str | os.PathLike[str], *, field: str = "CORAL_TRUSTED_KEYS") -> PublicKey:
    """A ``.pub`` file (SubjectPublicKeyInfo PEM); a ``.key`` file is refused (it must not sit on robots)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    p = Path(path).expanduser()
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(
            f"cannot read the public key file {p}: {exc.strerror or exc}",
            field=field,
            fix="List readable .pub files (from `coral key create` or `coral key export`), comma-separated.",
        ) from None
    if b"PRIVATE KEY" in data:
        raise ConfigError(
            f"{p} is a private key; robots need only the public one",
            field=field,
            fix="Give robots the .pub file (`coral key export NAME.key`) and keep the .key with the team.",
        )
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise ConfigError(
            f"{p} is not a PEM public key ({exc})",
            field=field,
            fix="Use the NAME.pub file of `coral key create` or `coral key export`.",
        ) from None
    if not isinstance(key, Ed25519PublicKey):
        raise ConfigError(
            f"{p} holds a {type(key).__name__}, not an Ed25519 key",
            field=field,
            fix="Team keys are Ed25519: `coral key create NAME`.",
        )
    return PublicKey(key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw), str(p))


class TrustedKeys:
    """The public keys a robot trusts (``CORAL_TRUSTED_KEYS``), by their raw bytes."""

    def __init__(self, keys: Iterable[PublicKey] = ()) -> None:
        self._by_raw = {k.raw: k for k in keys}

    @classmethod
    def from_paths(cls, paths: Sequence[str | os.PathLike[str]]) -> TrustedKeys:
        return cls(load_public_key(p) for p in paths)

    @classmethod
    def from_settings(cls) -> TrustedKeys | None:
        """The keys ``CORAL_TRUSTED_KEYS`` names; None where it is unset (signatures are then not required)."""
        from manager import constants

        paths = constants.load().trusted_keys
        return cls.from_paths(paths) if paths else None

    def __bool__(self) -> bool:
        return bool(self._by_raw)

    def __len__(self) -> int:
        return len(self._by_raw)

    def get(self, raw: bytes) -> PublicKey | None:
        return self._by_raw.get(raw)

    @property
    def key_ids(self) -> list[str]:
        return sorted(k.key_id for k in self._by_raw.values())


# --------------------------------------------------------------------------- payloads
@dataclass(frozen=True)
class Approval:
    """What a signature approves (the parsed payload)."""

    sha256: str
    backbone_hash: str
    task: str
    channel: str
    signed_at: datetime
    key_id: str = ""


def canonical_json(obj: Mapping[str, Any]) -> str:
    return json.dumps(dict(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def approval_payload(
    *, sha256: str, backbone_hash: str, task: str, channel: str, signed_at: datetime | None = None
) -> str:
    """The canonical payload of an approval of one expert file for one channel of one task."""
    return canonical_json(
        {
            "backbone_hash": backbone_hash.lower(),
            "channel": channel,
            "format": PAYLOAD_FORMAT,
            "sha256": sha256.lower(),
            "signed_at": format_time(signed_at or datetime.now(timezone.utc)),
            "task": normalize_instruction(task),
        }
    )


def parse_payload(payload: str) -> Approval:
    """The approval a payload states; ValueError naming what is wrong if it is not one, canonically written."""
    try:
        obj = json.loads(payload)
    except ValueError:
        raise ValueError("the payload is not JSON") from None
    if not isinstance(obj, dict) or set(obj) != _PAYLOAD_KEYS:
        raise ValueError(f"the payload must have exactly the keys {sorted(_PAYLOAD_KEYS)}")
    if not all(isinstance(v, str) for v in obj.values()):
        raise ValueError("every payload value must be a string")
    if obj["format"] != PAYLOAD_FORMAT:
        raise ValueError(f"the payload format is {obj['format']!r}, not {PAYLOAD_FORMAT!r}")
    if canonical_json(obj) != payload:
        raise ValueError("the payload is not in canonical form (sorted keys, no spaces, ASCII)")
    for key in ("sha256", "backbone_hash"):
        if not _SHA_RE.match(obj[key]):
            raise ValueError(f"the payload's {key} is not 64 lowercase hex digits")
    if not CHANNEL_RE.match(obj["channel"]):
        raise ValueError(f"the payload's channel {obj['channel']!r} is not a channel name")
    if normalize_instruction(obj["task"]) != obj["task"] or not obj["task"]:
        raise ValueError("the payload's task is not a normalized instruction")
    try:
        signed_at = parse_time(obj["signed_at"])
    except ValueError:
        raise ValueError(f"the payload's signed_at {obj['signed_at']!r} is not YYYY-MM-DDTHH:MM:SSZ") from None
    return Approval(obj["sha256"], obj["backbone_hash"], obj["task"], obj["channel"], signed_at)


@dataclass(frozen=True)
class Signature:
    """A signed approval as the registry stores and serves it."""

    key_id: str
    public_key: str  # base64 of the 32 raw bytes
    payload: str
    signature: str  # base64 of the 64-byte Ed25519 signature

    def to_dict(self) -> dict[str, str]:
        return {
            "key_id": self.key_id,
            "public_key": self.public_key,
            "payload": self.payload,
            "signature": self.signature,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Signature:
        return cls(
            str(d.get("key_id", "")),
            str(d.get("public_key", "")),
            str(d.get("payload", "")),
            str(d.get("signature", "")),
        )


def verify_signature(sig: Signature) -> Approval:
    """Check a signature against the public key it carries; the approval it states. ValueError if it fails.

    This proves only that *some* key signed; :func:`check_expert` decides whether that key is trusted.
    """
    key = PublicKey.from_b64(sig.public_key)
    raw_sig = _unb64(sig.signature, what="signature", length=64)
    try:
        data = sig.payload.encode("ascii")
    except UnicodeEncodeError:
        raise ValueError("the payload is not ASCII") from None
    if not key.verify(raw_sig, data):
        raise ValueError(f"the signature does not verify under key {key.key_id}")
    approval = parse_payload(sig.payload)
    return Approval(
        approval.sha256, approval.backbone_hash, approval.task, approval.channel, approval.signed_at, key.key_id
    )


def check_expert(
    record: Mapping[str, Any],
    signatures: Sequence[Mapping[str, Any] | Signature],
    trusted: TrustedKeys,
    *,
    backbone_hash: str | None,
    channel: str | None = None,
    task: str | None = None,
) -> Approval:
    """The trusted approval of ``record`` (an expert as the API returns it) among ``signatures``.

    ``task`` is the task the robot is about to use it for (default: the one the record states): the
    approval must name that task, so a registry cannot hand one task's approved expert to another.

    Raises :class:`~manager.errors.UntrustedExpertError` saying why each signature was not enough.
    Nothing here reads the file: the caller fetches it afterwards and the cache checks its bytes
    against ``record["sha256"]``, the hash this approval covers.
    """
    sha = str(record.get("sha256", "")).lower()
    task = normalize_instruction(task if task is not None else str(record.get("task_instruction", "")))
    backbone = (backbone_hash or str(record.get("backbone_hash", ""))).lower()
    what = f"expert {record.get('id')} ({sha[:12]}…, {task!r})" + (f" on channel {channel!r}" if channel else "")
    if not signatures:
        raise UntrustedExpertError(
            f"{what} carries no signature, and this robot accepts only experts approved by its trusted keys "
            f"({', '.join(trusted.key_ids) or 'none'}; CORAL_TRUSTED_KEYS)",
            field="signature",
            sha256=sha,
        )
    reasons: list[str] = []
    for item in signatures:
        sig = item if isinstance(item, Signature) else Signature.from_dict(item)
        try:
            presented = PublicKey.from_b64(sig.public_key)
        except ValueError as exc:
            reasons.append(f"malformed signature ({exc})")
            continue
        trusted_key = trusted.get(presented.raw)
        if trusted_key is None:
            reasons.append(f"signed by key {presented.key_id}, which this robot does not trust")
            continue
        try:
            approval = verify_signature(sig)
        except ValueError as exc:
            reasons.append(f"signature by trusted key {presented.key_id} is invalid: {exc}")
            continue
        mismatch = [
            f"{name} {got!r} (expected {want!r})"
            for name, got, want in (
                ("sha256", approval.sha256, sha),
                ("backbone_hash", approval.backbone_hash, backbone),
                ("task", approval.task, task),
            )
            if got != want
        ]
        if channel is not None and approval.channel != channel:
            mismatch.append(f"channel {approval.channel!r} (expected {channel!r})")
        if mismatch:
            reasons.append(
                f"signature by trusted key {presented.key_id} approves another expert: {'; '.join(mismatch)}"
            )
            continue
        return approval
    raise UntrustedExpertError(
        f"{what} has no valid signature by a trusted key: " + "; ".join(reasons), field="signature", sha256=sha
    )


__all__ = [
    "CHANNEL_RE",
    "PAYLOAD_FORMAT",
    "Approval",
    "KeyFiles",
    "PublicKey",
    "Signature",
    "SigningKey",
    "TrustedKeys",
    "approval_payload",
    "canonical_json",
    "check_expert",
    "create_key",
    "load_public_key",
    "load_signing_key",
    "parse_payload",
    "verify_signature",
]
