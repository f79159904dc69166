"""Every Redis key name and every timing constant of the farm, in one place.

The API (`service/`) and the workers (`worker/`) both import this module, so a key is spelled once.
All keys start with PREFIX so one Redis can be shared with other software and a farm's keys can be
listed with `SCAN MATCH tf:*`. Times are seconds unless the name ends in `_MS`.
"""
from __future__ import annotations

# Namespace of every key; short because it is repeated in every key of every task.
PREFIX = "tf"

# What a job id may look like (service.jobs makes uuid4 hex): an id is a key's suffix, and one
# with a ':' named the job's other keys (`<id>:plan`, `<id>:results`), read as the job's record
# (the API's 500s of a bad-input sweep, session 33); the client checks ids the same way
JOB_ID = r"[0-9A-Za-z_-]{1,64}"

# --- Queue -----------------------------------------------------------------------------------------
# Job priorities are integers in [PRIORITY_MIN, PRIORITY_MAX]; one stream per level so a worker can
# take strictly the highest level that has work (a single stream cannot be read out of order).
PRIORITY_MIN = 0
PRIORITY_MAX = 9
PRIORITY_DEFAULT = 5

# The consumer group every worker joins; one group per stream, so each task goes to one worker.
GROUP = "workers"

# Fair share within a priority: a job has at most this many of its tasks in its priority's stream
# at once, QUEUE_WINDOW_PER_WORKER per live worker (keys.WORKERS_LIVE) and never fewer than
# QUEUE_WINDOW_MIN; the rest wait in the job's backlog (job_backlog), and each task that leaves the
# stream for good (its commit) lets the next one in, at the stream's tail. So jobs of one priority
# take turns, and a small job submitted behind a big one waits for at most one window of the big
# one's tasks, not all of them (README: a one-task job sat 17 s behind a 3431-task job). Two per
# worker: every worker finds a next task of the job queued while it renders one. The window is
# an owner's (a token's), shared by its jobs with tasks queued in the stream (active_jobs), at
# least one a job: with a window a job, a burst of 10 jobs of one token took 10 turns to another
# token's one, whose lone job, submitted just after them, finished last of all (a QA sweep).
QUEUE_WINDOW_PER_WORKER = 2
QUEUE_WINDOW_MIN = 8


def active_jobs(stream: str, owner: str) -> str:
    """Set: ids of the owner's jobs with tasks in the stream or in their backlogs (its window's
    sharers; worker/lua.py publish adds a job, its last entry's commit or its end removes it)."""
    return f"{stream}:active:{owner}"

# Lease: a task taken and neither acknowledged nor renewed for this long is presumed lost (its worker
# died or hung) and may be reclaimed by another worker with XAUTOCLAIM. Long enough to survive a GC
# pause or a slow Embree build between renewals, short enough that a SIGKILLed worker delays a job
# by well under a minute.
LEASE_MS = 30_000

# Workers renew the leases of the tasks they hold this often: a third of the lease, so two renewals
# can be missed (a long numba call, a Redis hiccup) before the task is reclaimed.
RENEW_INTERVAL = LEASE_MS / 1000 / 3

# Each worker looks for lapsed leases (XAUTOCLAIM) this often while idle or between tasks, or every
# half lease if that is sooner (worker/queue.py); cheap (one command per stream), and a dead worker's
# task waits at most LEASE + RECLAIM_INTERVAL (1.5 leases with a short lease).
RECLAIM_INTERVAL = 5.0

# A blocking read waits at most this long for a task, so the worker loop wakes up regularly to
# heartbeat, reclaim and notice SIGTERM even on an idle farm.
BLOCK_MS = 1_000

# A task delivered more than this many times without a commit is poison (it kills or hangs every
# worker that takes it): it goes to the dead-letter stream and its job fails.
MAX_DELIVERIES = 5

# A task that raised an error on this many distinct workers is dead-lettered even before
# MAX_DELIVERIES: the fault follows the task, not a broken host.
MAX_FAILING_WORKERS = 3

# A worker renders a task in chunks of whole pixels of at most this many camera samples, and
# between chunks checks for SIGTERM, a lost lease and cancellation: this is how "workers stop a
# cancelled job's tasks between waves" (the kernels release the GIL, so lease renewal never waits
# for a chunk). Each chunk is a render_task call of its own, with its own wavefront tail: at 65k
# samples most of the bench's final tasks (~100-210k samples, 1e6 predicted rays) took 2-4 calls
# and ~0.7% more render CPU than one (bench/farm_scaling.py's job, same-process A/B). 262k
# samples is ~0.3 s of a core on the Cornell box (~5 rays per sample), a few seconds for the
# deepest scenes: still well inside RENEW_INTERVAL, and a SIGTERM hands back within that.
# Chunking by pixels does not change a single bit: rendering is per pixel and sample index.
RENDER_CHUNK_SAMPLES = 1 << 18

# --- Workers ---------------------------------------------------------------------------------------
# Each worker writes its state to the workers hash this often (GET /v1/workers shows it).
HEARTBEAT_INTERVAL = 2.0

# A worker whose heartbeat is older than this is reported as "lost" by GET /v1/workers...
WORKER_LOST_AFTER = 3 * HEARTBEAT_INTERVAL + 5.0

# ...and forgotten after this long, so the hash does not grow with every worker that ever ran.
WORKER_FORGET_AFTER = 3600.0

# Heartbeat states of a worker that has ended: "stopped" (it said so) or "crashed" (its pool saw
# its process die: worker/main.py CrashReport); never reported "lost".
WORKER_ENDED = ("stopped", "crashed")
# ... and of one serving: past its kernels' warm-up ("starting"), taking or rendering tasks. What a
# wait for a farm's workers waits for: a heartbeat alone may be a warm-up's (worker/main.py)
WORKER_SERVING = ("idle", "busy")
# every state a heartbeat may say, and "lost" (no heartbeat for WORKER_LOST_AFTER)
WORKER_STATES = ("starting", *WORKER_SERVING, "redis-down", "redis-full", *WORKER_ENDED, "lost")

# --- Jobs ------------------------------------------------------------------------------------------
# A finished (done, failed, cancelled) job's keys expire this long after it finished: long enough to
# fetch the image the next morning, short enough that a busy farm's memory stays bounded.
RETENTION = 7 * 24 * 3600

# A submission writes its pilot task specs, then creates the job (CREATE_JOB) in a second round
# trip; the specs carry this TTL until CREATE_JOB persists them with the job, so an API killed
# between the two leaves nothing behind for good. Far above the milliseconds between them, even on
# a stalled API; a job hash never exists without its specs being persisted first.
SUBMIT_TTL = 3600

# Uploaded scenes live this long after their last use (each job that uses one refreshes it).
SCENE_RETENTION = 30 * 24 * 3600

# Redis reconnection: the API and the workers retry a failed command with exponential backoff from
# BACKOFF_BASE up to BACKOFF_CAP seconds, RETRIES times, before giving up on it (the API then answers
# 503, the worker keeps retrying in its loop): rides out a Redis restart from its AOF.
BACKOFF_BASE = 0.05
BACKOFF_CAP = 2.0
RETRIES = 6

# Job states. `pilot` -> `scheduling` -> `final` -> `done`; `failed` and `cancelled` are terminal.
# The adaptive pilot (renderer.pilot_rounds.more_pilot) may go `scheduling` -> `pilot` again, once per round.
QUEUED, PILOT, SCHEDULING, FINAL, DONE, FAILED, CANCELLED = (
    "queued", "pilot", "scheduling", "final", "done", "failed", "cancelled")
STATES = (QUEUED, PILOT, SCHEDULING, FINAL, DONE, FAILED, CANCELLED)
TERMINAL = (DONE, FAILED, CANCELLED)

# Task kinds: render a pilot tile, run the scheduling stage, render a final task, run the
# verification round (renderer.verify: the final samples check the plan, a top-up may follow).
KIND_PILOT, KIND_SCHEDULE, KIND_FINAL, KIND_VERIFY = "pilot", "schedule", "final", "verify"

# The scheduling task of a job has this task id (pilot tasks are p0, p1, ...; final f0, f1, ...);
# the verification task this one. Top-up tasks continue the final numbering (f<n>, f<n+1>, ...), so
# they merge after the final stage's and a retry finds them among the final stage's ids.
SCHEDULE_TASK_ID = "s"
VERIFY_TASK_ID = "v"


def schedule_task_id(pilot_rounds: int = 1) -> str:
    """The scheduling task's id after the job's pilot_rounds-th pilot round (renderer.pilot_rounds.more_pilot):
    "s", then "s1", "s2", ... A round's scheduling task that asks for one more round ends; the next
    one gets a fresh id, so the deliveries of several rounds do not add up toward MAX_DELIVERIES in
    the tries hash, and a retry of a failed scheduling stage re-queues the id its round has
    (worker/lua.py COMMIT names it the same way)."""
    return SCHEDULE_TASK_ID if pilot_rounds <= 1 else f"{SCHEDULE_TASK_ID}{pilot_rounds - 1}"


# The job's `stage` field while its verification task runs (its state stays `final`).
VERIFYING = "verify"


def stream(priority: int) -> str:
    """Stream of one priority level (a Redis Stream; entries carry job and task ids only)."""
    return f"{PREFIX}:q:{priority}"


# The scheduling stage is short and gates every final task of its job: it gets a stream read before
# all job priorities, so a busy farm does not leave a job waiting in `scheduling`.
CONTROL_STREAM = f"{PREFIX}:q:control"

# Streams in the order a worker reads them: control first, then priorities from high to low.
STREAMS = (CONTROL_STREAM,) + tuple(stream(p) for p in range(PRIORITY_MAX, PRIORITY_MIN - 1, -1))

# Dead-letter stream: tasks that were delivered too often or failed on too many workers, with the
# error text; kept (capped at DEAD_LETTER_MAXLEN entries) for an operator to inspect.
DEAD_LETTER = f"{PREFIX}:dead"
DEAD_LETTER_MAXLEN = 10_000

# Workers hash: consumer name -> JSON heartbeat (host, pid, state, task, last heartbeat, tiles done).
WORKERS = f"{PREFIX}:workers"

# Sorted set: consumer name -> time of its last heartbeat (unix seconds), for the workers that have
# not stopped; a worker counts as live for the queue window while its heartbeat is younger than
# WORKER_LOST_AFTER. The window counted every heartbeat in WORKERS, stopped and lost ones kept an
# hour for GET /v1/workers among them: 6 restarts of one worker made its window 12 (a QA sweep).
WORKERS_LIVE = f"{PREFIX}:workers:live"

# Sorted set of all job ids scored by creation time (GET /v1/jobs pages through it, newest first),
# and one per state so listing by state does not scan every job.
JOBS = f"{PREFIX}:jobs"


def jobs_in_state(state: str) -> str:
    return f"{PREFIX}:jobs:{state}"


# Sorted set of the finished jobs scored by when their keys expire (finished + retention): an
# index entry cannot expire with its job, so the ids whose time has come are taken out of JOBS and
# the per-state sets (worker/lua.py PRUNE_INDEXES, on each submission, listing and scrape). They
# stayed there for good, and tolfarm_jobs{state} counted every job ever finished (a QA sweep).
JOBS_EXPIRY = f"{PREFIX}:jobs:expiry"

# Expired ids pruned per call: a bounded script however long nobody submitted, listed or scraped.
PRUNE_BATCH = 500


# Integer: bytes of Redis memory reserved for the unfinished jobs, each its estimate
# (service.capacity.job_bytes, the job hash's "reserve"), held from its admission to its end by the
# job scripts (worker/lua.py set_state). A new job is admitted only while the memory in use plus
# this plus its own estimate stays below the limit: without it, 15 jobs admitted one after another
# against the memory in use at their admission filled Redis between them, and none could finish
# (a fault sweep, session 26).
MEM_RESERVED = f"{PREFIX}:mem:reserved"


def in_flight(owner: str) -> str:
    """Set: ids of the owner's unfinished jobs ("" is everyone's without API tokens). Kept by the
    job scripts at every state change (worker/lua.py set_state); CREATE_JOB counts it and admits
    the job in one step, so the per-token limit holds under concurrent submissions."""
    return f"{PREFIX}:inflight:{owner}"


def scene(scene_id: str) -> str:
    """String: canonical scene JSON, by its content hash (renderer.scene.scene_hash)."""
    return f"{PREFIX}:scene:{scene_id}"


def job(job_id: str) -> str:
    """Hash: the job's spec (JSON), state, counters per stage, timestamps, error."""
    return f"{PREFIX}:job:{job_id}"


def job_tasks(job_id: str) -> str:
    """Hash: task id -> packed arrays (pixels, sample_start, sample_count) of that task."""
    return f"{PREFIX}:job:{job_id}:tasks"


def job_results(job_id: str) -> str:
    """Hash: task id -> packed result arrays. HSETNX on it is the idempotent commit: a task's first
    commit is stored and counted, any later one (a reclaimed task's slow first owner) is ignored."""
    return f"{PREFIX}:job:{job_id}:results"


def job_tries(job_id: str) -> str:
    """Hash: task id -> deliveries so far (our own count: a hand-back on SIGTERM re-queues the task
    as a new stream entry and does not count, which Redis's own delivery counter cannot express)."""
    return f"{PREFIX}:job:{job_id}:tries"


def job_failures(job_id: str) -> str:
    """Hash: "<task id>|<worker>" -> error text of that worker's failure of that task."""
    return f"{PREFIX}:job:{job_id}:failures"


def job_plan(job_id: str) -> str:
    """Hash: the scheduling stage's output (per-pixel camera samples, rates, predicted cost)."""
    return f"{PREFIX}:job:{job_id}:plan"


def job_image(job_id: str) -> str:
    """Hash: the job's merged image sums (service.assembly.write_merged), field "pieces" their
    count and "0", "1", ... the packed arrays' bytes in MERGED_PIECE_BYTES pieces."""
    return f"{PREFIX}:job:{job_id}:image"


# The merged image sums are stored in pieces of at most this many bytes: Redis refuses one value
# over its proto-max-bulk-len (512 MB by default: 56 bytes a pixel, so ~9.6 M pixels, within the
# farm's MAX_PIXELS) by resetting the connection, and the cache was then never stored (each
# download of a 4096^2 job merged its 16 384 results again: 12-16 s, ~10 GB in the API; found by a
# bad-input sweep, session 26). 64 MB keeps each command far below the limit and the query buffer.
MERGED_PIECE_BYTES = 64 << 20


def job_staged(job_id: str, token: str, name: str) -> str:
    """Hash: what one scheduling delivery (a token of its own: two deliveries of one entry may run
    at once, a stalled one and its reclaimer) wrote for its commit script to
    move into place behind its guard ("plan": the plan hash, "specs": the final tasks' specs), or
    to delete if the guard refuses it. Written with plain HSETs, not passed as the script's
    arguments: at 1024^2 they are ~120 MB, which Redis took 0.6-1.1 s to take through a script
    (against ~0.3 s as plain commands) while every worker waited for the final stage. It carries
    SUBMIT_TTL until then, so a delivery that dies between the two leaves nothing for good."""
    return f"{PREFIX}:job:{job_id}:staged:{token}:{name}"


def job_backlog(job_id: str) -> str:
    """List: the job's queued tasks beyond its window (QUEUE_WINDOW_*), oldest first, each
    "<kind> <task id>"; moved into the priority stream as its entries there are committed, deleted
    when the job ends. The job hash's `in_queue` counts its entries in the stream."""
    return f"{PREFIX}:job:{job_id}:backlog"


# Hash: stream name -> tasks held in the backlogs of that stream's jobs (GET /metrics adds them to
# the stream's queued tasks).
BACKLOG_COUNTS = f"{PREFIX}:q:backlog"


def job_keys(job_id: str) -> tuple[str, ...]:
    """Every key of one job, for expiry at the end of its retention."""
    return (job(job_id), job_tasks(job_id), job_results(job_id), job_tries(job_id),
            job_failures(job_id), job_plan(job_id), job_image(job_id))


# --- Metrics (GET /metrics) ------------------------------------------------------------------------
# Counters the workers increment, in one hash so a scrape reads them with one HGETALL and every API
# process reports the same numbers: "rays", "reclaimed", "committed:<kind>", "failed:<kind>",
# "latency_bucket:<kind>:<i>" (count per bucket), "latency_sum:<kind>". Never expires (counters
# only grow, as Prometheus expects; a Redis flush restarts them, which Prometheus handles as a reset).
METRICS = f"{PREFIX}:metrics"

# Upper bounds (seconds) of the task latency histogram's buckets (take to commit): from a tiny
# scheduling task to a final task of the default size on a slow core.
LATENCY_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0)

# Rays per second over the last RATE_WINDOW seconds, from per-RATE_BUCKET counters (one string key
# per bucket, expiring after the window): a scrape MGETs the window's complete buckets. A minute is
# long enough to smooth over tasks committing in bursts, short enough to show a farm slowing down.
RATE_BUCKET = 5
RATE_WINDOW = 60


def rays_bucket(bucket: int) -> str:
    """String: rays committed during [bucket * RATE_BUCKET, (bucket + 1) * RATE_BUCKET) unix seconds."""
    return f"{PREFIX}:metrics:rays:{bucket}"

# A worker pool child that dies (a task that crashes its process: segfault, OOM kill) is
# restarted after this many seconds (s): its task, its delivery already counted toward
# MAX_DELIVERIES, is marked as having crashed its worker and made reclaimable at once by the pool
# (worker/main.py CrashReport; after the lease if Redis cannot be told), so a task crashing every
# worker is dead-lettered; the pool keeps its size meanwhile; the pause stops a crash loop from
# spinning the CPU.
WORKER_RESTART_S = 1.0
# How long the pool waits, after a stop signal, for a child to hand back its task and exit before
# it kills it (worker/main.py): a child reaches a checkpoint within a fraction of a second, so one
# still running is stuck (its task comes back after its lease); below `tolfarm up`'s 15 s wait for
# the pool, so up never has to kill the pool's parent and orphan its children.
WORKER_STOP_S = 10.0
# A pool child checks this often whether its pool's parent is still alive (worker/main.py): a
# parent killed with SIGKILL cannot forward the stop, and its orphans would keep taking tasks.
# Once a second is free (one getppid call) and well inside WORKER_STOP_S.
PARENT_POLL_S = 1.0

# --- Command-line client ---------------------------------------------------------------------------
# `tolfarm submit --wait` keeps polling through an API that is down or answers 503 (restarting, or
# its Redis restarting from its AOF: BACKOFF_* x RETRIES above is ~5 s) for this long, backing off
# from CLIENT_BACKOFF_BASE to CLIENT_BACKOFF_CAP seconds: the job carries on meanwhile, so a blip
# must not end the wait; an API gone for minutes is worth saying so and stopping (rc 2).
CLIENT_WAIT_RETRY_S = 120.0
CLIENT_BACKOFF_BASE = 0.5
CLIENT_BACKOFF_CAP = 10.0
