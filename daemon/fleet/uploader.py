"""The object-store side: one thread that sends the outbox's upload lane in order to an
S3-compatible store (boto3), each file verified, then announced on the broker.

Per file: its size, SHA-256 and expected ETag (file_digest) are computed first; an object
already under the key with the same three is not sent again (re-uploads are idempotent: a kill
-9 after the upload and before the outbox's delete costs one HEAD). Files above
``MULTIPART_BYTES`` go in parts of that size, each request with its SHA-256 for the store to
check; then the object's size, digest and ETag are read back and must match the file before
the item leaves the outbox (the ETag is the store's own MD5 of what it received). A file deleted
before its turn (retention) is dropped with an error in the journal: the outbox holds paths,
not copies. boto3 is imported on this thread, at the link's start.
"""
from __future__ import annotations

import hashlib
import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from .link_faults import LinkFault, LinkFaults
from .outbox import Item, Lane, Outbox
from .settings import FleetSection
from .topics import artifact_payload, encode, site_topic

log = logging.getLogger(__name__)

MULTIPART_BYTES: Final = 8 * 1024 * 1024     # S3's parts are 5 MiB..5 GiB; 8 MiB is boto3's default
IDLE_WAIT_S: Final = 5.0
RETRY_MIN_S: Final = 0.5
CONNECT_TIMEOUT_S: Final = 5.0
READ_TIMEOUT_S: Final = 60.0
DIGEST_KEY: Final = "sha256"                 # x-amz-meta-sha256: the whole file's hex digest
AUTH_CODES: Final = frozenset({"InvalidAccessKeyId", "SignatureDoesNotMatch", "AccessDenied", "403",
                               "InvalidToken", "ExpiredToken"})
STORE_FAULTS: Final = tuple(f for f in LinkFault if f.name.startswith("STORE_"))


class UploadError(Exception):
    def __init__(self, fault: LinkFault, message: str) -> None:
        super().__init__(message)
        self.fault = fault


@dataclass(frozen=True)
class FileDigest:
    size: int
    sha256: str          # hex, of the whole file
    etag: str            # the ETag an S3 store gives this file as this module uploads it


def file_digest(path: Path, part_bytes: int = MULTIPART_BYTES) -> FileDigest:
    """Size, SHA-256 and the expected ETag of a file: S3's ETag of a plain PUT is the MD5 of the
    bytes it stored; of a multipart upload, the MD5 of the parts' MD5s and "-<parts>". The store
    computes it from what it received, so comparing it checks the bytes end to end whatever
    the store does with the checksums a request carries."""
    sha = hashlib.sha256()
    whole = hashlib.md5(usedforsecurity=False)
    parts: list[bytes] = []
    size = 0
    with open(path, "rb") as f:
        while block := f.read(part_bytes):
            sha.update(block)
            whole.update(block)
            parts.append(hashlib.md5(block, usedforsecurity=False).digest())
            size += len(block)
    if size < part_bytes:
        etag = whole.hexdigest()
    else:
        etag = f"{hashlib.md5(b''.join(parts), usedforsecurity=False).hexdigest()}-{len(parts)}"
    return FileDigest(size, sha.hexdigest(), etag)


def make_s3_client(endpoint: str, ca_file: Path | None) -> Any:
    """A boto3 S3 client for the store: credentials from boto3's standard chain."""
    import boto3
    from botocore.config import Config

    return boto3.session.Session().client(
        "s3", endpoint_url=endpoint, verify=str(ca_file) if ca_file is not None else True,
        config=Config(connect_timeout=CONNECT_TIMEOUT_S, read_timeout=READ_TIMEOUT_S,
                      retries={"max_attempts": 2, "mode": "standard"}, s3={"addressing_style": "path"}))


def classify(exc: BaseException, where: str) -> UploadError:
    """A boto3/botocore error as the link fault it is."""
    from botocore import exceptions as bx

    if isinstance(exc, UploadError):
        return exc
    from boto3.exceptions import S3UploadFailedError

    if isinstance(exc, S3UploadFailedError) and exc.__context__ is not None:    # upload_file's wrapper
        exc = exc.__context__
    if isinstance(exc, bx.NoCredentialsError | bx.PartialCredentialsError):
        return UploadError(LinkFault.STORE_CREDENTIALS, f"{where}: no S3 credentials (boto3's chain: "
                                                        f"AWS_ACCESS_KEY_ID/..., AWS_SHARED_CREDENTIALS_FILE)")
    if isinstance(exc, bx.SSLError):
        return UploadError(LinkFault.STORE_TLS, f"{where}: TLS refused: {exc}")
    if isinstance(exc, bx.EndpointConnectionError | bx.ConnectionClosedError | bx.ConnectTimeoutError
                  | bx.ReadTimeoutError):
        return UploadError(LinkFault.STORE_UNREACHABLE, f"{where}: {exc}")
    if isinstance(exc, bx.ClientError):
        code = str(exc.response.get("Error", {}).get("Code", ""))
        if code in AUTH_CODES:
            return UploadError(LinkFault.STORE_AUTH, f"{where}: {code}: the store refused the credentials")
        if code == "NoSuchBucket":
            return UploadError(LinkFault.STORE_BUCKET, f"{where}: the bucket does not exist")
        return UploadError(LinkFault.STORE_UPLOAD, f"{where}: {code}: {exc}")
    if isinstance(exc, bx.BotoCoreError | OSError):
        return UploadError(LinkFault.STORE_UNREACHABLE, f"{where}: {exc}")
    raise exc


class Uploader:
    def __init__(self, settings: FleetSection, outbox: Outbox, faults: LinkFaults) -> None:
        self.settings = settings
        self.outbox = outbox
        self.faults = faults
        self.uploaded = 0                 # objects verified in the store (this process)
        self.skipped = 0                  # ... of which already there (idempotent re-upload)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fleet-s3", daemon=True)
        self._s3: Any = None

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self.outbox.wake()
        # an upload in progress is left to the daemon's exit: the outbox sends it again
        self._thread.join(2.0)

    def _run(self) -> None:
        # boto3's import holds the GIL for ~1 s of module code: done now, while the daemon
        # starts, rather than at the first upload, when it delayed a control answer (socket bench)
        try:
            self._client()
        except Exception:
            log.exception("fleet uploader: the S3 client could not be made; retried at the first upload")
        wait = RETRY_MIN_S
        while not self._stop.is_set():
            item = self.outbox.wait_oldest(Lane.UPLOAD, IDLE_WAIT_S)
            if item is None or self._stop.is_set():
                continue
            try:
                self._send(item)
                self.outbox.done(item.seq)
                self.faults.clear(*STORE_FAULTS)
                wait = RETRY_MIN_S
                continue
            except UploadError as exc:
                self.faults.open(exc.fault, str(exc))
                self.outbox.failed(item.seq, str(exc))
            except Exception:
                log.exception("fleet uploader: unexpected error on %s", item.topic)
                self.outbox.failed(item.seq, "internal error")
            self._stop.wait(wait)
            wait = min(2 * wait, self.settings.retry_max_s)

    def _client(self) -> Any:
        if self._s3 is None:
            self._s3 = make_s3_client(self.settings.store_endpoint, self.settings.ca_file)
        return self._s3

    def _send(self, item: Item) -> None:
        spec = json.loads(item.payload)
        key, path = item.topic, Path(spec["path"])
        try:
            local = file_digest(path)
        except OSError as exc:
            log.error("fleet: %s is gone before its upload to %s (%s); dropped", path, key, exc.strerror or exc)
            return
        where = f"{self.settings.store_endpoint} bucket {self.settings.bucket} key {key}"
        try:
            if self._stored(key) == local:
                self.skipped += 1                # a re-upload after a kill: already there, verified
            else:
                self._put(path, key, local, spec)
                stored = self._stored(key)
                if stored != local:
                    raise UploadError(LinkFault.STORE_UPLOAD, f"{where}: the stored object does not match the "
                                                              f"file (stored {stored}, file {local})")
        except Exception as exc:
            raise classify(exc, where) from None
        self.uploaded += 1
        log.debug("fleet: uploaded %s (%d bytes)", key, local.size)
        self.outbox.put(Lane.EVENT, site_topic(self.settings.rig, spec["site"], "artifact"),
                        encode(artifact_payload(self.settings.rig, spec["site"], spec["job"], key, local.size,
                                                local.sha256)))

    def _stored(self, key: str) -> FileDigest | None:
        """What the store holds under ``key`` (its size, the digest we stored, its ETag); None when absent."""
        from botocore.exceptions import ClientError

        try:
            head = self._client().head_object(Bucket=self.settings.bucket, Key=key)
        except ClientError as exc:
            if str(exc.response.get("Error", {}).get("Code", "")) in ("404", "NoSuchKey", "NotFound"):
                return None
            raise
        return FileDigest(int(head["ContentLength"]), head.get("Metadata", {}).get(DIGEST_KEY, ""),
                          str(head.get("ETag", "")).strip('"'))

    def _put(self, path: Path, key: str, local: FileDigest, spec: dict) -> None:
        """A plain PUT below MULTIPART_BYTES, else parts of that size; each request carries its
        SHA-256 (``ChecksumAlgorithm``), which stores that check refuse on a mismatch."""
        from boto3.s3.transfer import TransferConfig

        config = TransferConfig(multipart_threshold=MULTIPART_BYTES, multipart_chunksize=MULTIPART_BYTES,
                                use_threads=False)
        meta = {DIGEST_KEY: local.sha256, "rig": self.settings.rig, "site": spec["site"], "job": spec["job"]}
        if local.size < MULTIPART_BYTES:
            self._client().put_object(Bucket=self.settings.bucket, Key=key, Body=path.read_bytes(), Metadata=meta,
                                      ChecksumAlgorithm="SHA256")
            return
        self._client().upload_file(str(path), self.settings.bucket, key, Config=config,
                                   ExtraArgs={"Metadata": meta, "ChecksumAlgorithm": "SHA256"})
