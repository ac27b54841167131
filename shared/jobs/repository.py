"""Job and episode records in Redis: they outlive any worker or API process.

Keys (under a namespace): `job:<id>` JSON record; `job:<id>:cancel` flag; `job:<id>:lease` the worker running it
(expires unless renewed); `running` the stage jobs in state running (sorted by when they entered it) and `dispatched`
the queued stage jobs whose task was sent (sorted by when), for the reaper; `job:<id>:resends` how often the reaper
sent a lost task again;
`episode:<id>` JSON record; `episode:<id>:jobs` and `tenant:<t>:episodes` sorted sets by creation time;
`webhooks` the outbox (sorted by when each is due), `webhook:<id>` a delivery;
`tenant:<t>:active` its unfinished pipeline jobs; `tenant:<t>:rate:<minute>` its request count;
`tenant:<t>:idem:<key>` an Idempotency-Key's claim (episode id, request fingerprint), expiring;
`reaper` the worker whose reaper has the turn (expires unless renewed).
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from shared.contracts.jobs import (EpisodeRecord, IdempotencyClaim, JobError, JobRecord, JobState, WebhookDelivery,
                                  utcnow)
from shared.errors import ErrorCode, Sitcoms3dError


class JobNotFound(Sitcoms3dError):
    code = ErrorCode.NOT_FOUND


def new_id(kind: str) -> str:
    return f"{kind}_{uuid.uuid4().hex[:20]}"


class JobRepository:
    def __init__(self, client: redis.Redis, namespace: str = "s3d") -> None:
        self.r = client
        self.ns = namespace

    @classmethod
    def from_url(cls, url: str, namespace: str = "s3d", retry_s: float = 0.0) -> "JobRepository":
        """With `retry_s`, each call retries through a Redis outage of about that long (workers), else fails fast."""
        retry = {} if not retry_s else {
            "retry": Retry(ExponentialBackoff(cap=2.0, base=0.2), retries=math.ceil(retry_s / 2.0) + 3),
            "retry_on_error": [redis.ConnectionError, redis.TimeoutError]}
        return cls(redis.Redis.from_url(url, socket_timeout=10, socket_connect_timeout=5, **retry), namespace)

    def _key(self, *parts: str) -> str:
        return ":".join((self.ns, *parts))

    def ping(self) -> None:
        self.r.ping()

    # ---- episodes -------------------------------------------------------------------------------------
    def claim_idempotency_key(self, tenant: str, key: str, claim: IdempotencyClaim, ttl_s: int) -> IdempotencyClaim | None:
        """Reserve `key` for `claim` (expiring after ttl_s); None when reserved, else the claim that holds it."""
        idem = self._key("tenant", tenant, "idem", key)
        if self.r.set(idem, claim.model_dump_json(), nx=True, ex=ttl_s):
            return None
        raw = self.r.get(idem)
        if raw is None:  # expired between the two calls: try once more
            return None if self.r.set(idem, claim.model_dump_json(), nx=True, ex=ttl_s) else self.claim_of(tenant, key)
        return IdempotencyClaim.parse_stored(raw)

    def claim_of(self, tenant: str, key: str) -> IdempotencyClaim | None:
        raw = self.r.get(self._key("tenant", tenant, "idem", key))
        return None if raw is None else IdempotencyClaim.parse_stored(raw)

    def release_idempotency_key(self, tenant: str, key: str, claim: IdempotencyClaim) -> None:
        """Drop the reservation if it is still `claim`'s (a request that failed before storing its episode)."""
        idem = self._key("tenant", tenant, "idem", key)
        with self.r.pipeline(transaction=True) as pipe:
            try:
                pipe.watch(idem)
                raw = pipe.get(idem)
                if raw is None or IdempotencyClaim.parse_stored(raw).episode_id != claim.episode_id:
                    return
                pipe.multi()
                pipe.delete(idem)
                pipe.execute()
            except redis.WatchError:
                return  # someone else changed it: theirs now

    def create_episode(self, episode: EpisodeRecord, jobs: list[JobRecord]) -> None:
        """Store an episode with its jobs, its first stage marked as dispatched (its caller sends that task next; if
        the send fails or the message is lost, the reaper sends it again)."""
        score = episode.created_at.timestamp()
        pipe = self.r.pipeline(transaction=True)
        pipe.set(self._key("episode", episode.id), episode.model_dump_json())
        pipe.zadd(self._key("dispatched"), {episode.stage_job_ids[episode.stages[0]]: time.time()})
        pipe.zadd(self._key("tenant", episode.tenant, "episodes"), {episode.id: score})
        pipe.sadd(self._key("tenant", episode.tenant, "active"), episode.pipeline_job_id)
        for i, job in enumerate(jobs):
            pipe.set(self._key("job", job.id), job.model_dump_json())
            pipe.zadd(self._key("episode", episode.id, "jobs"), {job.id: score + i * 1e-3})
        pipe.execute()

    def active_pipelines(self, tenant: str) -> int:
        """The tenant's pipelines not yet finished; finished (or vanished) ones leave the set as they are seen."""
        key = self._key("tenant", tenant, "active")
        ids = [i.decode() for i in self.r.smembers(key)]
        jobs = self.get_jobs(ids)
        done = [i for i in ids if i not in jobs or jobs[i].state.terminal]
        if done:
            self.r.srem(key, *done)
        return len(ids) - len(done)

    def count_request(self, tenant: str, window_s: int = 60) -> tuple[int, int]:
        """Count one request in the tenant's current window: (requests so far in it, seconds until it ends)."""
        now = time.time()
        window = int(now // window_s)
        key = self._key("tenant", tenant, "rate", str(window))
        pipe = self.r.pipeline(transaction=True)
        pipe.incr(key)
        pipe.expire(key, 2 * window_s)
        count, _ = pipe.execute()
        return int(count), int((window + 1) * window_s - now) + 1

    def find_episode(self, episode_id: str) -> EpisodeRecord | None:
        raw = self.r.get(self._key("episode", episode_id))
        return None if raw is None else EpisodeRecord.model_validate_json(raw)

    def get_episode(self, episode_id: str, tenant: str | None = None) -> EpisodeRecord:
        raw = self.r.get(self._key("episode", episode_id))
        if raw is None:
            raise JobNotFound(f"no episode {episode_id!r}")
        ep = EpisodeRecord.model_validate_json(raw)
        if tenant is not None and ep.tenant != tenant:
            raise JobNotFound(f"no episode {episode_id!r}")  # never reveal another tenant's ids
        return ep

    def list_episodes(self, tenant: str, offset: int = 0, limit: int = 50) -> tuple[list[EpisodeRecord], int]:
        key = self._key("tenant", tenant, "episodes")
        ids = [i.decode() for i in self.r.zrevrange(key, offset, offset + limit - 1)]
        return [self.get_episode(i) for i in ids], int(self.r.zcard(key))

    # ---- jobs -----------------------------------------------------------------------------------------
    def get_job(self, job_id: str, tenant: str | None = None) -> JobRecord:
        raw = self.r.get(self._key("job", job_id))
        if raw is None:
            raise JobNotFound(f"no job {job_id!r}")
        job = JobRecord.model_validate_json(raw)
        if tenant is not None and job.tenant != tenant:
            raise JobNotFound(f"no job {job_id!r}")
        return job

    def get_jobs(self, job_ids: list[str], chunk: int = 1000) -> dict[str, JobRecord]:
        """The records of those of `job_ids` that exist, by id: one MGET per `chunk` ids (the reaper's passes)."""
        found: dict[str, JobRecord] = {}
        for start in range(0, len(job_ids), chunk):
            part = job_ids[start:start + chunk]
            for job_id, raw in zip(part, self.r.mget([self._key("job", i) for i in part])):
                if raw is not None:
                    found[job_id] = JobRecord.model_validate_json(raw)
        return found

    def list_jobs(self, episode_id: str, offset: int = 0, limit: int = 50) -> tuple[list[JobRecord], int]:
        key = self._key("episode", episode_id, "jobs")
        ids = [i.decode() for i in self.r.zrange(key, offset, offset + limit - 1)]
        return [self.get_job(i) for i in ids], int(self.r.zcard(key))

    def update_job(self, job_id: str, change: Callable[[JobRecord], None]) -> JobRecord:
        """Read-modify-write under WATCH, so concurrent updates (worker progress, API cancel) never get lost.

        A job in a terminal state is not changed again: a late progress report cannot revive a cancelled job.
        """
        key = self._key("job", job_id)
        while True:
            with self.r.pipeline() as pipe:
                try:
                    pipe.watch(key)
                    raw = pipe.get(key)
                    if raw is None:
                        raise JobNotFound(f"no job {job_id!r}")
                    job = JobRecord.model_validate_json(raw)
                    if job.state.terminal:
                        return job
                    change(job)
                    job.updated_at = utcnow()
                    pipe.multi()
                    pipe.set(key, job.model_dump_json())
                    if job.state.terminal:
                        self._count_finish(pipe, job)
                        self._notify_finish(pipe, job)
                    if job.kind == "stage" and job.state == JobState.RUNNING:
                        pipe.zadd(self._key("running"), {job.id: time.time()}, nx=True)
                    else:
                        pipe.zrem(self._key("running"), job.id)
                    if job.state != JobState.QUEUED:
                        pipe.zrem(self._key("dispatched"), job.id)
                    pipe.execute()
                    return job
                except redis.WatchError:
                    continue

    # ---- counters for metrics (services/api/metrics.py) -----------------------------------------------
    def _count_finish(self, pipe: redis.client.Pipeline, job: JobRecord) -> None:
        stats = self._key("stats")
        stage = job.stage.value if job.stage else "pipeline"
        pipe.hincrby(stats, f"finished|{stage}|{job.state.value}", 1)
        if job.error is not None:
            pipe.hincrby(stats, f"error|{stage}|{job.error.code.value}", 1)
        if job.started_at is not None and job.finished_at is not None:
            pipe.hincrbyfloat(stats, f"seconds|{stage}", (job.finished_at - job.started_at).total_seconds())

    def _notify_finish(self, pipe: redis.client.Pipeline, job: JobRecord) -> None:
        """A finished pipeline of an episode with a webhook: its notification joins the outbox in the same
        transaction, so it is sent even if this process dies right after."""
        if job.kind != "pipeline":
            return
        episode = self.find_episode(job.episode_id)
        if episode is None or not episode.webhook_url:
            return
        body = {"event": "pipeline.finished", "episode_id": episode.id, "pipeline_job_id": job.id,
                "state": job.state.value, "error": job.error.model_dump(mode="json") if job.error else None,
                "stage_job_ids": {k.value: v for k, v in episode.stage_job_ids.items()},
                "finished_at": job.finished_at.isoformat() if job.finished_at else None}
        delivery = WebhookDelivery(id=new_id("hook"), tenant=episode.tenant, url=episode.webhook_url, body=body)
        pipe.set(self._key("webhook", delivery.id), delivery.model_dump_json())
        pipe.zadd(self._key("webhooks"), {delivery.id: time.time()})

    # ---- webhook outbox -------------------------------------------------------------------------------
    def claim_due_webhook(self, now: float, claim_s: float) -> WebhookDelivery | None:
        """The next delivery due by `now`, moved `claim_s` into the future so no other worker sends it meanwhile
        (if this one dies, it comes due again then)."""
        outbox = self._key("webhooks")
        for raw_id in self.r.zrangebyscore(outbox, "-inf", now, start=0, num=5):
            with self.r.pipeline(transaction=True) as pipe:
                try:
                    pipe.watch(outbox)
                    score = pipe.zscore(outbox, raw_id)
                    if score is None or score > now:
                        continue
                    pipe.multi()
                    pipe.zadd(outbox, {raw_id: now + claim_s})
                    pipe.execute()
                except redis.WatchError:
                    continue
            raw = self.r.get(self._key("webhook", raw_id.decode()))
            if raw is None:
                self.r.zrem(outbox, raw_id)
                continue
            return WebhookDelivery.model_validate_json(raw)
        return None

    def reschedule_webhook(self, delivery: WebhookDelivery, at: float) -> None:
        pipe = self.r.pipeline(transaction=True)
        pipe.set(self._key("webhook", delivery.id), delivery.model_dump_json())
        pipe.zadd(self._key("webhooks"), {delivery.id: at})
        pipe.execute()

    def drop_webhook(self, delivery_id: str) -> None:
        pipe = self.r.pipeline(transaction=True)
        pipe.zrem(self._key("webhooks"), delivery_id)
        pipe.delete(self._key("webhook", delivery_id))
        pipe.execute()

    def pending_webhooks(self) -> int:
        return int(self.r.zcard(self._key("webhooks")))

    def count_event(self, name: str) -> None:
        """One more of a delivery event (lease_takeover, reaper_requeue, reaper_gave_up)."""
        self.r.hincrby(self._key("stats"), f"event|{name}", 1)

    def stats(self) -> dict[str, float]:
        return {k.decode(): float(v) for k, v in self.r.hgetall(self._key("stats")).items()}

    def mark_running(self, job_id: str, message: str = "started") -> JobRecord:
        def change(job: JobRecord) -> None:
            job.state = JobState.RUNNING
            job.attempts += 1
            job.message = message
            job.started_at = job.started_at or utcnow()

        return self.update_job(job_id, change)

    def report_progress(self, job_id: str, fraction: float, message: str) -> JobRecord:
        def change(job: JobRecord) -> None:
            job.progress = min(1.0, max(job.progress if job.state == JobState.RUNNING else 0.0, fraction))
            job.message = message

        return self.update_job(job_id, change)

    def add_warning(self, job_id: str, warning: str) -> JobRecord:
        return self.update_job(job_id, lambda job: job.warnings.append(warning))

    def finish(self, job_id: str, state: JobState, message: str = "", error: JobError | None = None,
               artifacts: list[str] | None = None) -> JobRecord:
        assert state.terminal

        def change(job: JobRecord) -> None:
            job.state = state
            job.message = message or job.message
            job.error = error
            if state == JobState.SUCCEEDED:
                job.progress = 1.0
            if artifacts is not None:
                job.artifacts = sorted(set(job.artifacts) | set(artifacts))
            job.finished_at = utcnow()

        return self.update_job(job_id, change)

    # ---- cancellation and leases ----------------------------------------------------------------------
    def request_cancel(self, job_id: str) -> None:
        self.r.set(self._key("job", job_id, "cancel"), "1")

    def cancel_requested(self, job_id: str) -> bool:
        return bool(self.r.exists(self._key("job", job_id, "cancel")))

    def _lease_key(self, job_id: str) -> str:
        return self._key("job", job_id, "lease")

    def acquire_lease(self, job_id: str, owner: str, ttl_s: int) -> bool:
        """At most one worker runs a job. False while another owner's lease lives; a dead worker's lease expires."""
        key = self._lease_key(job_id)
        if self.r.set(key, owner, nx=True, ex=ttl_s):
            return True
        return (self.r.get(key) or b"").decode() == owner

    # Renew our claim, or take it if it lapsed (its holder died, or Redis restarted) and nobody else holds it.
    _CLAIM = """
    local holder = redis.call('GET', KEYS[1])
    if holder == ARGV[1] then return redis.call('EXPIRE', KEYS[1], ARGV[2]) end
    if not holder then redis.call('SET', KEYS[1], ARGV[1], 'EX', ARGV[2]) return 1 end
    return 0
    """

    def _claim(self, key: str, owner: str, ttl_s: int) -> bool:
        return bool(self.r.eval(self._CLAIM, 1, key, owner, ttl_s))

    # Delete a claim only if `owner` still holds it.
    _RELEASE = """
    if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
    return 0
    """

    def renew_lease(self, job_id: str, owner: str, ttl_s: int) -> bool:
        """False once another worker holds the job: this one must stop and leave the record to it."""
        return self._claim(self._lease_key(job_id), owner, ttl_s)

    def claim_reaper_turn(self, owner: str, ttl_s: int) -> bool:
        """One reaper at a time (every worker process runs one) checks the running and the dispatched jobs: True
        while `owner` holds the turn (renewed for `ttl_s`), or took it from a holder that stopped renewing it."""
        return self._claim(self._key("reaper"), owner, ttl_s)

    def release_reaper_turn(self, owner: str) -> None:
        self.r.eval(self._RELEASE, 1, self._key("reaper"), owner)

    def lease_holder(self, job_id: str) -> str | None:
        return self.lease_holders([job_id])[job_id]

    def lease_holders(self, job_ids: list[str], chunk: int = 1000) -> dict[str, str | None]:
        """Each job's lease owner (None: no live lease), one MGET per `chunk` ids (the reaper's passes)."""
        out: dict[str, str | None] = {}
        for start in range(0, len(job_ids), chunk):
            part = job_ids[start:start + chunk]
            for job_id, holder in zip(part, self.r.mget([self._lease_key(i) for i in part])):
                out[job_id] = holder.decode() if holder else None
        return out

    def release_lease(self, job_id: str, owner: str) -> None:
        key = self._lease_key(job_id)
        if (self.r.get(key) or b"").decode() == owner:
            self.r.delete(key)

    # ---- the reaper's view --------------------------------------------------------------------------------
    def running_job_ids(self) -> list[str]:
        return [i.decode() for i in self.r.zrange(self._key("running"), 0, -1)]

    def mark_dispatched(self, job_id: str) -> None:
        """The job's task is about to be sent: from now on a message for it must exist while it is queued."""
        self.r.zadd(self._key("dispatched"), {job_id: time.time()})

    def dispatched_before(self, before: float) -> dict[str, float]:
        """Queued stage jobs whose task was sent before `before` (epoch seconds), with when it was."""
        found = self.r.zrangebyscore(self._key("dispatched"), "-inf", before, withscores=True)
        return {i.decode(): score for i, score in found}

    def undispatch(self, job_id: str) -> None:
        """Drop a job that is gone or no longer queued from the index (update_job does so on every change)."""
        self.r.zrem(self._key("dispatched"), job_id)

    # Mark a re-send, once among several reapers: only if the job was last sent at the time the caller saw.
    _CLAIM_RESEND = """
    local score = redis.call('ZSCORE', KEYS[1], ARGV[1])
    if not score or tonumber(score) ~= tonumber(ARGV[2]) then return -1 end
    redis.call('ZADD', KEYS[1], ARGV[3], ARGV[1])
    return redis.call('INCR', KEYS[2])
    """

    def claim_resend(self, job_id: str, sent_at: float) -> int | None:
        """Claim the re-send of a job whose task was last sent at `sent_at`: how many re-sends it has had with this
        one, or None when another reaper re-sent it (or it left the queue) meanwhile."""
        count = int(self.r.eval(self._CLAIM_RESEND, 2, self._key("dispatched"), self._key("job", job_id, "resends"),
                                job_id, repr(sent_at), time.time()))
        return None if count < 0 else count

    def requeue_orphan(self, job_id: str, message: str) -> JobRecord | None:
        """Put a running stage job with no live lease back to queued, atomically (one of several reapers wins).
        Returns the job if this call re-queued it, None if it has a lease, is not running, or is gone."""
        def requeue(job: JobRecord) -> None:
            job.state, job.message, job.updated_at = JobState.QUEUED, message, utcnow()

        return self._settle_unleased(job_id, requeue, lease_owner=None, retry_on_change=False)

    def give_up_unfinished(self, job_id: str, message: str, error: JobError, lease_owner: str | None = None
                           ) -> JobRecord | None:
        """Fail a running stage job out of attempts, atomically against its lease: only while no worker holds it
        (or `lease_owner`, the caller, does), so a worker taking the job meanwhile keeps it. Returns the failed job,
        or None if it was left alone (leased by another, no longer running, or gone)."""
        def fail(job: JobRecord) -> None:
            job.state, job.message, job.error = JobState.FAILED, message, error
            job.updated_at = job.finished_at = utcnow()

        return self._settle_unleased(job_id, fail, lease_owner, retry_on_change=True)

    def _settle_unleased(self, job_id: str, update: Callable[[JobRecord], None], lease_owner: str | None,
                         retry_on_change: bool) -> JobRecord | None:
        """Apply `update` to a running job that no worker but `lease_owner` holds, watching the job and its lease so
        that a worker taking it meanwhile wins; the job leaves the running index. A change seen meanwhile means
        another actor settled it (`retry_on_change` False) or that it must be judged again (True)."""
        key, lease = self._key("job", job_id), self._lease_key(job_id)
        while True:
            with self.r.pipeline() as pipe:
                try:
                    pipe.watch(key, lease)
                    raw = pipe.get(key)
                    if raw is None:
                        pipe.multi()
                        pipe.zrem(self._key("running"), job_id)
                        pipe.execute()
                        return None
                    job = JobRecord.model_validate_json(raw)
                    holder = pipe.get(lease)
                    if job.state != JobState.RUNNING or (holder is not None and holder.decode() != lease_owner):
                        return None
                    update(job)
                    pipe.multi()
                    pipe.set(key, job.model_dump_json())
                    pipe.zrem(self._key("running"), job_id)
                    if job.state == JobState.QUEUED:  # re-queued: its caller sends the task
                        pipe.zadd(self._key("dispatched"), {job_id: time.time()})
                    if job.state.terminal:
                        self._count_finish(pipe, job)
                        self._notify_finish(pipe, job)
                    pipe.execute()
                    return job
                except redis.WatchError:
                    if not retry_on_change:
                        return None  # changed meanwhile (a worker took it, another reaper re-queued it)


__all__ = ["JobRepository", "JobNotFound", "new_id"]
