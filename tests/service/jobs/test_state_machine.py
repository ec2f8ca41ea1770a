"""The job state machine, called directly on an in-process SQLite database: every transition a
worker, a rank, the reaper and a user can make, and the ones they must not.
No process, no broker."""

from datetime import timedelta

import pytest

from curiosity.service.errors import Conflict, NotFound
from curiosity.service.jobs import lifecycle as jobs
from curiosity.service.storage.tables import Job, JobEvent, JobRank
from curiosity.service.timestamps import utcnow


def queued(session, workers: int = 1, kind: str = "train") -> str:
    return jobs.create_job(session, kind=kind, config={"workers": workers}, owner="key-a").id


def status(session, job_id: str) -> str:
    session.expire_all()
    return session.get(Job, job_id).status


def statuses(session, job_id: str) -> list[str]:
    return [e.data["status"] for e in jobs.events_after(session, job_id) if e.type == "status"]


def test_claim_takes_the_lease_once_and_counts_the_attempt(session):
    job_id = queued(session)
    assert jobs.claim(session, job_id, "w1")
    assert not jobs.claim(
        session, job_id, "w2"
    )  # the second message of the same job finds it running
    job = session.get(Job, job_id)
    assert (job.status, job.worker, job.attempts) == (jobs.RUNNING, "w1", 1)
    assert statuses(session, job_id) == [jobs.QUEUED, jobs.RUNNING]


def test_a_canceled_or_ended_job_is_never_claimed(session):
    canceled = queued(session)
    assert jobs.cancel(session, canceled).status == jobs.CANCELED
    assert not jobs.claim(session, canceled, "w1")
    done = queued(session)
    jobs.claim(session, done, "w1")
    assert jobs.finish(session, done, "w1", jobs.SUCCEEDED, model_id="m1")
    assert not jobs.claim(session, done, "w2")
    assert session.get(Job, done).progress == 1.0


def test_cancel_ends_a_queued_job_now_and_flags_a_running_one(session):
    running = queued(session)
    jobs.claim(session, running, "w1")
    job = jobs.cancel(session, running)
    assert (job.status, job.cancel_requested) == (jobs.RUNNING, True)  # it stops at its next check
    assert jobs.finish(session, running, "w1", jobs.CANCELED)
    with pytest.raises(Conflict, match="already ended"):
        jobs.cancel(session, running)


def test_only_the_lease_holder_heartbeats_finishes_or_requeues(session):
    job_id = queued(session)
    jobs.claim(session, job_id, "w1")
    assert jobs.heartbeat(session, job_id, "w2", progress=0.5) is None
    assert not jobs.finish(session, job_id, "w2", jobs.SUCCEEDED)
    assert not jobs.requeue(session, job_id, "w2", "not mine")
    assert jobs.heartbeat(session, job_id, "w1", progress=0.5).progress == 0.5
    assert jobs.finish(session, job_id, "w1", jobs.FAILED, error="boom")
    assert jobs.heartbeat(session, job_id, "w1") is None  # an ended job's lease is gone
    assert statuses(session, job_id) == [jobs.QUEUED, jobs.RUNNING, jobs.FAILED]


def test_the_reaper_requeues_a_stale_lease_and_the_old_worker_loses_it(session):
    job_id = queued(session)
    jobs.claim(session, job_id, "w1")
    later = utcnow() + timedelta(seconds=61)
    assert jobs.reap(session, lease_s=60, resend_s=3600, now=utcnow()) == []  # still fresh
    assert jobs.reap(session, lease_s=60, resend_s=3600, now=later) == [job_id]
    assert status(session, job_id) == jobs.QUEUED
    assert jobs.heartbeat(session, job_id, "w1") is None  # the lost worker must stop
    assert jobs.claim(session, job_id, "w2")
    assert session.get(Job, job_id).attempts == 2
    assert [e.data.get("reason") for e in jobs.events_after(session, job_id) if e.type == "status"][
        2
    ] == "worker lost"


def test_the_reaper_resends_a_queued_job_whose_message_was_lost(session):
    job_id = queued(session)
    assert jobs.reap(session, lease_s=60, resend_s=30, now=utcnow()) == []
    assert jobs.reap(session, lease_s=60, resend_s=30, now=utcnow() + timedelta(seconds=31)) == [
        job_id
    ]
    # sent again now: not once more on the next sweep
    assert jobs.reap(session, lease_s=60, resend_s=30, now=utcnow() + timedelta(seconds=40)) == []


def test_ranks_are_claimed_each_once_and_a_lost_rank_requeues_the_whole_job(session):
    job_id = queued(session, workers=3)
    assert jobs.claim(session, job_id, "w0")  # rank 0
    assert [jobs.claim_rank(session, job_id, w) for w in ("w1", "w2", "w3")] == [1, 2, None]
    assert jobs.rank_heartbeat(session, job_id, 1, "w1") is not None
    assert jobs.rank_heartbeat(session, job_id, 1, "w2") is None  # not its rank
    # rank 2 goes silent while rank 0 and rank 1 keep beating
    later = utcnow() + timedelta(seconds=61)
    session.query(JobRank).filter_by(job_id=job_id, rank=1).update({"heartbeat_at": later})
    session.query(Job).filter_by(id=job_id).update({"heartbeat_at": later})
    session.commit()
    assert (
        jobs.reap(session, lease_s=60, resend_s=3600, now=later) == [job_id] * 3
    )  # one message a rank
    assert status(session, job_id) == jobs.QUEUED
    assert session.query(JobRank).filter_by(job_id=job_id).count() == 0
    assert jobs.rank_heartbeat(session, job_id, 1, "w1") is None


def test_rank_zero_gives_the_job_back_and_a_claim_makes_fresh_ranks(session):
    job_id = queued(session, workers=2)
    jobs.claim(session, job_id, "w0")
    assert jobs.set_rendezvous(session, job_id, "w0", "127.0.0.1:29500")
    assert not jobs.set_rendezvous(session, job_id, "w1", "127.0.0.1:1")
    assert jobs.claim_rank(session, job_id, "w1") == 1
    assert jobs.requeue(session, job_id, "w0", "rank 1 is gone")
    job = session.get(Job, job_id)
    assert (job.status, job.worker, job.rendezvous) == (jobs.QUEUED, None, None)
    assert jobs.claim(session, job_id, "w2")
    assert jobs.claim_rank(session, job_id, "w3") == 1  # the rank is free again


def test_fail_ends_a_running_job_whoever_holds_it(session):
    job_id = queued(session)
    assert not jobs.fail(session, job_id, "not running yet")
    jobs.claim(session, job_id, "w1")
    assert jobs.fail(session, job_id, "rank 1: out of memory")
    assert (status(session, job_id), session.get(Job, job_id).error) == (
        jobs.FAILED,
        "rank 1: out of memory",
    )


def test_a_job_of_another_key_is_not_found(session):
    job_id = queued(session)
    assert jobs.get_job(session, job_id, owner="key-a").id == job_id
    with pytest.raises(NotFound):
        jobs.get_job(session, job_id, owner="key-b")
    with pytest.raises(NotFound):
        jobs.cancel(session, job_id, owner="key-b")
    assert status(session, job_id) == jobs.QUEUED
    assert session.query(JobEvent).filter_by(job_id=job_id).count() == 1
