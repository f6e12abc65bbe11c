"""Blobs in an S3-compatible object store (AWS S3, MinIO, moto): ``s3://bucket/prefix``.

Keys are the local store's layout under the prefix: ``<prefix>/ab/cd/<sha256>``.

Uploads: spool locally, then one multipart upload to the final key
------------------------------------------------------------------
The request body is spooled to a local temp file (hashed while written, exactly
as in :mod:`registry.store.local`, whose writer and locks we reuse) because
:func:`manager.format.validate_expert_file` needs random access to the whole
file and the content address is only known once the last byte is hashed. Only
after validation does :meth:`S3BlobStore.commit` stream the spool to its final
key as a multipart upload (one ``s3_part_bytes`` part in memory at a time:
the registry's RSS grows by about one part, ``benchmarks/upload_memory.py``),
re-hashing the bytes it sends; ``CompleteMultipartUpload`` makes the object
appear atomically, so a reader never sees half an object. On any failure
(network, a spool that changed under us) the multipart upload is aborted and
nothing remains in the bucket.

Trade-off, against streaming each request straight to a temp key while it
arrives and then copying it server side: that overlaps the transfer to S3 with
the client's upload, but needs the validator to read the object back from S3
(ranged GETs over the network), a server-side copy of every byte to the final
key, and leaves temp keys to collect after crashes. Spooling costs local disk
for the uploads in flight and a second pass over the bytes after the upload,
but refused files never reach the bucket at all, and an interrupted commit
leaves only an incomplete multipart upload that S3 does not list as an object
(``coral gc`` aborts those once older than the grace period).

Downloads: :meth:`read` streams ``GetObject`` with a ``Range``; with
``CORAL_PRESIGN_DOWNLOADS=1`` the API answers 307 to :meth:`presigned_url`.

Faults of the object store (:func:`s3_fault`): botocore first retries on its own
(standard mode: 5 attempts with backoff, on 5xx, throttling and dropped
connections); what still fails is answered 503 ``storage_unavailable`` with
``Retry-After`` (a 5xx, a timeout, a connection reset, a part the store lost so
``CompleteMultipartUpload`` refuses the upload, which is then aborted), or 507
``insufficient_storage`` where the store says it is full (MinIO's
``XMinioStorageFull``). A full local spool disk is the local store's 507.

Uploads against gc, on every host: the database orders them (upload intents,
:mod:`registry.intents`); gc keeps blobs and multipart uploads whose sha256 a
live intent names. The spool folder's file lock orders only a backup (shared)
against gc and purge (exclusive) on one host. An upload that finds its bytes
already stored still refreshes the object's ``LastModified`` (a self-copy), so
the grace period restarts too.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable, Collection, Iterator
from contextlib import AbstractContextManager
from typing import Any
from urllib.parse import urlparse

from manager.errors import ConfigError, CoralError
from registry.errors import StorageFullError, StorageUnavailableError, UploadInterruptedError
from registry.settings import Settings
from registry.store.base import BlobInfo, BlobWriter, is_sha256, storage_fault
from registry.store.local import LocalBlobStore, LocalBlobWriter

log = logging.getLogger("registry.store.s3")
MIN_PART_BYTES = 5 * 1024 * 1024
MULTIPART_PREFIX = "s3-multipart:"


def _error_code(exc: Exception) -> str:
    response: dict[str, Any] = getattr(exc, "response", None) or {}
    return str(response.get("Error", {}).get("Code", ""))


def _is_not_found(exc: Exception) -> bool:
    return _error_code(exc) in {"404", "NoSuchKey", "NotFound", "NoSuchBucket"}


#: S3 error codes worth asking again for (besides any 5xx): throttling, timeouts, a lost part.
_RETRYABLE_CODES = frozenset(
    {
        "SlowDown",
        "RequestTimeout",
        "RequestTimeTooSkewed",
        "InternalError",
        "ServiceUnavailable",
        "InvalidPart",
        "InvalidPartOrder",
        "NoSuchUpload",
        "OperationAborted",
    }
)
_FULL_CODES = frozenset({"XMinioStorageFull", "StorageFull", "QuotaExceeded"})


def s3_fault(exc: BaseException, *, action: str, where: str) -> StorageFullError | StorageUnavailableError | None:
    """The registry's answer to an exception of an S3 call: 507 if the store is full, 503 if it failed
    in a way that passes (or its operator can fix), None for anything else (a bug: 500)."""
    from botocore.exceptions import BotoCoreError, ClientError

    if isinstance(exc, ClientError):
        response: dict[str, Any] = getattr(exc, "response", None) or {}
        status = int(response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
        code = _error_code(exc)
        message = str(response.get("Error", {}).get("Message", "")) or str(exc)
        said = f"the object store {where} answered {status or '?'} {code}: {message[:300]}"
        if status == 507 or code in _FULL_CODES:
            return StorageFullError(f"{action} failed: {said}.", where=where, field="file")
        if status >= 500 or code in _RETRYABLE_CODES:
            return StorageUnavailableError(f"{action} failed: {said}.", field="file")
        if code in {"AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch", "NoSuchBucket", "AllAccessDisabled"}:
            return StorageUnavailableError(
                f"{action} failed: {said}.",
                field="file",
                fix="The registry's S3 settings are wrong: check the bucket in CORAL_STORAGE_URL and the credentials "
                "(CORAL_S3_ACCESS_KEY_ID, AWS_* variables); retry after they are fixed.",
            )
        return None
    if isinstance(exc, BotoCoreError):
        return StorageUnavailableError(
            f"{action} failed: the object store {where} could not be reached or stopped answering "
            f"({type(exc).__name__}: {str(exc)[:300]}).",
            field="file",
        )
    return None


def parse_s3_url(url: str) -> tuple[str, str]:
    """``s3://bucket/some/prefix`` -> ("bucket", "some/prefix")."""
    parsed = urlparse(url)
    if parsed.scheme != "s3" or not parsed.netloc:
        raise ConfigError(
            f"CORAL_STORAGE_URL {url!r} is not an s3://bucket[/prefix] URL",
            field="CORAL_STORAGE_URL",
            fix="Use s3://BUCKET or s3://BUCKET/PREFIX, e.g. s3://coral-experts/prod.",
        )
    return parsed.netloc, parsed.path.strip("/")


class S3BlobStore:
    """Content-addressed blobs in one bucket under one prefix (see module docstring)."""

    def __init__(
        self,
        *,
        bucket: str,
        prefix: str,
        client: Any,
        spool_dir: str | os.PathLike[str],
        part_bytes: int = 16 * 1024 * 1024,
        presign_client: Any = None,
        presign_expires_seconds: int = 900,
    ) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.client = client
        self.presign_client = presign_client or client
        self.presign_expires_seconds = presign_expires_seconds
        self.part_bytes = max(MIN_PART_BYTES, part_bytes)
        # The local spool: temp files, their flocks and the commit/gc lock, as in the local store.
        self.spool = LocalBlobStore(spool_dir)

    @classmethod
    def from_settings(cls, settings: Settings) -> S3BlobStore:
        import boto3
        from botocore.config import Config

        bucket, prefix = parse_s3_url(settings.storage_url)
        endpoint = (
            settings.s3_endpoint_url
            or os.environ.get("AWS_ENDPOINT_URL_S3")
            or os.environ.get("AWS_ENDPOINT_URL")
            or None
        )
        region = (
            settings.s3_region or os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1"
        )
        config = Config(
            signature_version="s3v4",
            retries={"max_attempts": 5, "mode": "standard"},
            # A store that stalls fails the call (then botocore retries it) instead of holding a request for
            # botocore's default minute; 30 s still covers a 64 MiB part on a slow link.
            connect_timeout=10,
            read_timeout=30,
            max_pool_connections=64,
            # MinIO and most S3-compatible servers want path-style URLs; AWS picks its own.
            s3={"addressing_style": "path"} if endpoint else {},
        )
        kwargs: dict[str, Any] = {"region_name": region, "config": config}
        if settings.s3_access_key_id:
            kwargs["aws_access_key_id"] = settings.s3_access_key_id
            kwargs["aws_secret_access_key"] = settings.s3_secret_access_key
        session = boto3.session.Session()
        client = session.client("s3", endpoint_url=endpoint, **kwargs)
        presign_client = None
        if settings.s3_presign_endpoint_url:
            presign_client = session.client("s3", endpoint_url=settings.s3_presign_endpoint_url, **kwargs)
        store = cls(
            bucket=bucket,
            prefix=prefix,
            client=client,
            spool_dir=settings.data_dir / "s3-spool",
            part_bytes=settings.s3_part_bytes,
            presign_client=presign_client,
            presign_expires_seconds=settings.presign_expires_seconds,
        )
        store.ensure_bucket()
        return store

    def ensure_bucket(self) -> None:
        """Fail at start, with a clear message, if the bucket cannot be reached; create it if missing."""
        try:
            self.client.head_bucket(Bucket=self.bucket)
            return
        except Exception as exc:
            if not _is_not_found(exc):
                raise ConfigError(
                    f"cannot reach bucket {self.bucket!r}: {exc}",
                    field="CORAL_STORAGE_URL",
                    fix="Check AWS_ENDPOINT_URL / CORAL_S3_ENDPOINT_URL and the credentials (AWS_ACCESS_KEY_ID, ...).",
                ) from None
        try:
            self.client.create_bucket(Bucket=self.bucket)
            log.info("created bucket %s", self.bucket)
        except Exception as exc:
            if _error_code(exc) not in {"BucketAlreadyOwnedByYou", "BucketAlreadyExists"}:
                raise ConfigError(
                    f"bucket {self.bucket!r} does not exist and could not be created: {exc}",
                    field="CORAL_STORAGE_URL",
                    fix="Create the bucket first (e.g. `mc mb`, `aws s3 mb`) or grant s3:CreateBucket.",
                ) from None

    def describe(self) -> str:
        endpoint = getattr(getattr(self.client, "meta", None), "endpoint_url", "")
        return f"s3://{self.bucket}/{self.prefix} at {endpoint}"

    def key_for(self, sha256: str) -> str:
        if not is_sha256(sha256):
            raise ValueError(f"not a sha256: {sha256[:80]!r}")
        tail = f"{sha256[:2]}/{sha256[2:4]}/{sha256}"
        return f"{self.prefix}/{tail}" if self.prefix else tail

    # ------------------------------------------------------------------ writing
    def new_upload(self) -> LocalBlobWriter:
        return self.spool.new_upload()

    def commit(self, writer: BlobWriter) -> bool:
        assert isinstance(writer, LocalBlobWriter)
        sha = writer.sha256
        if sha is None:
            raise RuntimeError("commit() before finish()")
        key = self.key_for(sha)
        try:
            if self.stat(sha) is not None:
                self._touch(key)
                return False
            self._multipart_upload(writer, key, sha)
            return True
        except CoralError:
            raise
        except OSError as exc:  # the spool file could not be read back
            raise storage_fault(exc, action="reading the spooled upload", where=self.spool.root) from exc
        except Exception as exc:
            fault = s3_fault(exc, action=f"storing blob {sha}", where=self.describe())
            if fault is None:
                raise
            raise fault from exc
        finally:
            writer.abort()  # the spool file is no longer needed either way

    def _touch(self, key: str) -> None:
        """Refresh ``LastModified`` (self-copy with new metadata) so gc's grace period restarts."""
        try:
            self.client.copy_object(
                Bucket=self.bucket,
                Key=key,
                CopySource={"Bucket": self.bucket, "Key": key},
                MetadataDirective="REPLACE",
                ContentType="application/octet-stream",
                Metadata={"coral-touched": "1"},
            )
        except Exception as exc:  # best effort: the object is there, the row will be committed
            log.warning("could not refresh %s: %s", key, exc)

    def _multipart_upload(self, writer: LocalBlobWriter, key: str, sha: str) -> None:
        upload_id = self.client.create_multipart_upload(
            Bucket=self.bucket, Key=key, ContentType="application/octet-stream", Metadata={"sha256": sha}
        )["UploadId"]
        try:
            parts: list[dict[str, Any]] = []
            digest = hashlib.sha256()
            with open(writer.path, "rb", buffering=0) as fh:
                number = 1
                while True:
                    data = fh.read(self.part_bytes)
                    if not data and parts:
                        break
                    digest.update(data)
                    etag = self.client.upload_part(
                        Bucket=self.bucket, Key=key, UploadId=upload_id, PartNumber=number, Body=data
                    )["ETag"]
                    parts.append({"PartNumber": number, "ETag": etag})
                    number += 1
                    last = len(data) < self.part_bytes
                    # Let go of this part before reading the next: `data = fh.read(...)` alone keeps the old
                    # part alive until the new one is read, two parts in memory (measured: 141 MB growth at 64 MiB).
                    del data
                    if last:
                        break
            if digest.hexdigest() != sha:
                raise OSError(f"spooled upload changed on disk: hashed {sha}, re-read {digest.hexdigest()}")
            self.client.complete_multipart_upload(
                Bucket=self.bucket, Key=key, UploadId=upload_id, MultipartUpload={"Parts": parts}
            )
        except BaseException as failure:
            gone = isinstance(failure, Exception) and self._upload_gone(key, upload_id, failure)
            if not gone:
                try:
                    self.client.abort_multipart_upload(Bucket=self.bucket, Key=key, UploadId=upload_id)
                except Exception as exc:
                    log.warning("could not abort multipart upload %s of %s (gc will): %s", upload_id, key, exc)
            if gone:
                # Only `coral gc` aborts other processes' multipart uploads, and only those no live intent names.
                raise UploadInterruptedError(
                    f"the multipart upload of {key} was aborted before it completed", field="file"
                ) from failure
            raise

    def _upload_gone(self, key: str, upload_id: str, failure: Exception) -> bool:
        """Did someone else abort this multipart upload? (S3 says NoSuchUpload; moto answers 500, so ask.)"""
        if _error_code(failure) == "NoSuchUpload":
            return True
        if not getattr(failure, "response", None):
            return False  # not an S3 answer (network, our own check)
        try:
            self.client.list_parts(Bucket=self.bucket, Key=key, UploadId=upload_id, MaxParts=1)
        except Exception as exc:
            return _error_code(exc) in {"NoSuchUpload", "404", "NotFound"}
        return False

    # ------------------------------------------------------------------ reading
    def stat(self, sha256: str) -> BlobInfo | None:
        try:
            head = self.client.head_object(Bucket=self.bucket, Key=self.key_for(sha256))
        except ValueError:
            return None
        except Exception as exc:
            if _is_not_found(exc):
                return None
            fault = s3_fault(exc, action=f"looking up blob {sha256}", where=self.describe())
            if fault is None:
                raise
            raise fault from exc
        return BlobInfo(sha256=sha256, size=int(head["ContentLength"]), mtime=head["LastModified"].timestamp())

    def read(
        self, sha256: str, start: int = 0, end: int | None = None, *, chunk_size: int = 1 << 20
    ) -> Iterator[bytes]:
        """The object's bytes; ``GetObject`` is sent at once, so a store that fails is answered 503
        before a download's headers go out (a failure later cuts the body: robots resume)."""
        if end is not None and end <= start:
            return iter(())
        kwargs: dict[str, Any] = {"Bucket": self.bucket, "Key": self.key_for(sha256)}
        if start or end is not None:
            kwargs["Range"] = f"bytes={start}-" + ("" if end is None else str(end - 1))
        try:
            body = self.client.get_object(**kwargs)["Body"]
        except Exception as exc:
            fault = (
                None if _is_not_found(exc) else s3_fault(exc, action=f"reading blob {sha256}", where=self.describe())
            )
            if fault is None:
                raise
            raise fault from exc
        return self._chunks(body, sha256, chunk_size)

    def _chunks(self, body: Any, sha256: str, chunk_size: int) -> Iterator[bytes]:
        try:
            yield from body.iter_chunks(chunk_size)
        except Exception as exc:
            fault = s3_fault(exc, action=f"reading blob {sha256}", where=self.describe())
            if fault is None:
                raise
            raise fault from exc
        finally:
            body.close()

    def presigned_url(self, sha256: str) -> str:
        """A time-limited GET URL for the blob (``CORAL_PRESIGN_DOWNLOADS=1``)."""
        url: str = self.presign_client.generate_presigned_url(
            "get_object",
            Params={"Bucket": self.bucket, "Key": self.key_for(sha256)},
            ExpiresIn=self.presign_expires_seconds,
        )
        return url

    # ------------------------------------------------------------------ maintenance
    def delete(self, sha256: str) -> bool:
        if self.stat(sha256) is None:
            return False
        try:
            self.client.delete_object(Bucket=self.bucket, Key=self.key_for(sha256))
        except Exception as exc:
            fault = s3_fault(exc, action=f"deleting blob {sha256}", where=self.describe())
            if fault is None:
                raise
            raise fault from exc
        return True

    def iter_blobs(self) -> Iterator[BlobInfo]:
        paginator = self.client.get_paginator("list_objects_v2")
        root = f"{self.prefix}/" if self.prefix else ""
        for page in paginator.paginate(Bucket=self.bucket, Prefix=root):
            for obj in page.get("Contents", []):
                key: str = obj["Key"]
                sha = key.rsplit("/", 1)[-1]
                if is_sha256(sha) and key == self.key_for(sha):
                    yield BlobInfo(sha256=sha, size=int(obj["Size"]), mtime=obj["LastModified"].timestamp())

    def clean_temp(
        self, *, older_than: float, dry_run: bool = False, in_use: Callable[[], Collection[str]] | None = None
    ) -> tuple[list[str], int]:
        """Spool files of dead uploads, and multipart uploads started before ``older_than`` and never completed.

        A multipart upload to the key of a sha256 that ``in_use()`` names (a live upload intent, read
        after the listing: any upload listed here had its intent before) is kept, however old.
        """
        removed, in_flight = self.spool.clean_temp(older_than=older_than, dry_run=dry_run)
        paginator = self.client.get_paginator("list_multipart_uploads")
        root = f"{self.prefix}/" if self.prefix else ""
        listed = [up for page in paginator.paginate(Bucket=self.bucket, Prefix=root) for up in page.get("Uploads", [])]
        protected = set(in_use()) if in_use is not None and listed else set()
        for up in listed:
            if up["Initiated"].timestamp() >= older_than or up["Key"].rsplit("/", 1)[-1] in protected:
                in_flight += 1
                continue
            if not dry_run:
                try:
                    self.client.abort_multipart_upload(Bucket=self.bucket, Key=up["Key"], UploadId=up["UploadId"])
                except Exception as exc:
                    if not _is_not_found(exc) and _error_code(exc) != "NoSuchUpload":
                        raise
            removed.append(f"{MULTIPART_PREFIX}{up['Key']}")
        return removed, in_flight

    def commit_guard(self) -> AbstractContextManager[None]:
        return self.spool.commit_guard()

    def gc_guard(self) -> AbstractContextManager[None]:
        return self.spool.gc_guard()
