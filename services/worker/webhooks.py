"""Webhooks: when a pipeline ends, its episode's `webhook_url` gets a signed JSON POST, as an alternative to polling.

The notification is put in a Redis outbox in the transaction that finishes the pipeline (JobRepository), and each
worker's reaper thread sends what is due (`deliver_due`), retrying failures with exponential back-off up to
`webhook_max_attempts`. Signature: `X-Sitcoms3d-Signature: sha256=<hex HMAC-SHA256 of "<timestamp>.<body>">` with the
tenant's secret (`SITCOMS3D_WEBHOOK_SECRETS`), `X-Sitcoms3d-Timestamp: <unix seconds>`; a receiver recomputes it
(`signature`) and refuses stale timestamps. Delivery is at least once: the body's `pipeline_job_id` identifies it.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import time
from collections.abc import Callable

import httpx

from shared.config import Settings
from shared.contracts.jobs import WebhookDelivery
from shared.jobs.repository import JobRepository

log = logging.getLogger(__name__)

Post = Callable[..., httpx.Response]


def signature(secret: str, timestamp: str, body: bytes) -> str:
    return "sha256=" + hmac.new(secret.encode(), timestamp.encode() + b"." + body, hashlib.sha256).hexdigest()


def backoff_s(attempts: int, settings: Settings) -> float:
    return min(settings.webhook_backoff_s * 2 ** (attempts - 1), settings.webhook_max_backoff_s)


def send(delivery: WebhookDelivery, secret: str, timeout_s: float, post: Post = httpx.post) -> str | None:
    """POST one delivery; None when the receiver answered 2xx, else what went wrong."""
    body = json.dumps(delivery.body, sort_keys=True).encode()
    stamp = str(int(time.time()))
    headers = {"Content-Type": "application/json", "X-Sitcoms3d-Timestamp": stamp,
               "X-Sitcoms3d-Signature": signature(secret, stamp, body), "X-Sitcoms3d-Delivery": delivery.id}
    try:
        response = post(delivery.url, content=body, headers=headers, timeout=timeout_s, follow_redirects=False)
    except httpx.HTTPError as exc:
        return f"{type(exc).__name__}: {exc}"
    return None if 200 <= response.status_code < 300 else f"HTTP {response.status_code}"


def deliver_due(repo: JobRepository, settings: Settings, now: float | None = None, post: Post = httpx.post,
                limit: int = 20) -> int:
    """Send up to `limit` due deliveries; how many were accepted by their receivers."""
    delivered = 0
    for _ in range(limit):
        at = time.time() if now is None else now
        delivery = repo.claim_due_webhook(at, claim_s=settings.webhook_timeout_s * 2 + 30)
        if delivery is None:
            break
        secret = settings.webhook_secrets.get(delivery.tenant)
        error = "no webhook secret for this tenant any more" if secret is None else \
            send(delivery, secret, settings.webhook_timeout_s, post)
        delivery.attempts += 1
        if error is None:
            repo.drop_webhook(delivery.id)
            delivered += 1
            continue
        delivery.last_error = error
        if delivery.attempts >= settings.webhook_max_attempts or secret is None:
            log.warning("webhook %s to %s given up after %d attempts: %s", delivery.id, delivery.url,
                        delivery.attempts, error)
            repo.drop_webhook(delivery.id)
            repo.count_event("webhook_gave_up")
            continue
        repo.reschedule_webhook(delivery, at + backoff_s(delivery.attempts, settings))
    return delivered
