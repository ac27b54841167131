"""S3 backend (boto3). S3 PUTs are atomic: an object becomes visible only when its upload completes."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from shared.store.base import (ObjectInfo, ObjectNotFound, ObjectStore, check_range, copy_stream_to_file, join_key,
                               validate_key)
from shared.errors import TransientError


class S3Store(ObjectStore):
    def __init__(self, bucket: str, prefix: str = "", endpoint_url: str | None = None, region: str = "us-east-1",
                 client=None) -> None:
        import boto3
        from botocore.config import Config

        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.client = client or boto3.client(
            "s3", endpoint_url=endpoint_url, region_name=region,
            config=Config(retries={"max_attempts": 5, "mode": "standard"}),
        )

    def _k(self, key: str) -> str:
        return join_key(self.prefix, validate_key(key)) if self.prefix else validate_key(key)

    def _not_found(self, exc: Exception) -> bool:
        code = getattr(exc, "response", {}).get("Error", {}).get("Code", "")
        return code in ("404", "NoSuchKey", "NotFound")

    def put_bytes(self, key: str, data: bytes) -> None:
        self.client.put_object(Bucket=self.bucket, Key=self._k(key), Body=data)

    def put_file(self, key: str, path: Path) -> None:
        self.client.upload_file(str(path), self.bucket, self._k(key))

    def get_bytes(self, key: str) -> bytes:
        try:
            return self.client.get_object(Bucket=self.bucket, Key=self._k(key))["Body"].read()
        except self.client.exceptions.ClientError as exc:
            if self._not_found(exc):
                raise ObjectNotFound(f"no object {key!r}") from exc
            raise

    def get_file(self, key: str, dest: Path) -> Path:
        return copy_stream_to_file(self.iter_chunks(key), dest)

    def iter_chunks(self, key: str, chunk_size: int = 1 << 20) -> Iterator[bytes]:
        try:
            body = self.client.get_object(Bucket=self.bucket, Key=self._k(key))["Body"]
        except self.client.exceptions.ClientError as exc:
            if self._not_found(exc):
                raise ObjectNotFound(f"no object {key!r}") from exc
            raise
        return body.iter_chunks(chunk_size)

    def get_range(self, key: str, start: int, length: int) -> bytes:
        check_range(start, length)
        if length == 0:
            self.size(key)  # no such thing as an empty Range; still ObjectNotFound for a missing key
            return b""
        try:
            resp = self.client.get_object(Bucket=self.bucket, Key=self._k(key), Range=f"bytes={start}-{start + length - 1}")
        except self.client.exceptions.ClientError as exc:
            if self._not_found(exc):
                raise ObjectNotFound(f"no object {key!r}") from exc
            if getattr(exc, "response", {}).get("Error", {}).get("Code", "") == "InvalidRange":
                return b""  # start at or past the end
            raise
        body = resp["Body"].read()
        if not resp.get("ContentRange"):  # a server that ignores Range sends the whole object (200, not 206)
            body = body[start:start + length]
        return body

    def size(self, key: str) -> int:
        try:
            return int(self.client.head_object(Bucket=self.bucket, Key=self._k(key))["ContentLength"])
        except self.client.exceptions.ClientError as exc:
            if self._not_found(exc):
                raise ObjectNotFound(f"no object {key!r}") from exc
            raise

    def version(self, key: str) -> str:
        try:
            return str(self.client.head_object(Bucket=self.bucket, Key=self._k(key))["ETag"])
        except self.client.exceptions.ClientError as exc:
            if self._not_found(exc):
                raise ObjectNotFound(f"no object {key!r}") from exc
            raise

    def list(self, prefix: str = "") -> list[ObjectInfo]:
        base = self.prefix + "/" if self.prefix else ""
        out = []
        paginator = self.client.get_paginator("list_objects_v2")
        for page in paginator.paginate(Bucket=self.bucket, Prefix=base + prefix):
            for obj in page.get("Contents", []):
                out.append(ObjectInfo(key=obj["Key"][len(base):], size=int(obj["Size"]),
                                      modified=obj["LastModified"].timestamp()))
        return sorted(out, key=lambda i: i.key)

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self._k(key))

    def ping(self) -> None:
        try:
            self.client.head_bucket(Bucket=self.bucket)
        except Exception as exc:  # noqa: BLE001 - any failure means "unreachable" to a health check
            raise TransientError(f"S3 bucket {self.bucket!r} unreachable: {exc}") from exc
