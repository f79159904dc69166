"""The Lua scripts that make every multi-key change of the farm atomic.

Each job script takes KEYS[1..7] = service.keys.job_keys(job_id) (job, tasks, results, tries,
failures, plan, image), then its own keys; and ARGV[1..4] = job id, now (unix seconds), key prefix,
retention (seconds), then its own arguments. The per-state job index keys are derived from the
prefix inside the script (fine on a single Redis; a Redis Cluster deployment would need hash tags).

Redis runs a script to completion before any other command, so a state check and the change it
guards can never be interleaved with another process's: that is what makes "the last pilot commit
starts the scheduling stage exactly once" and "a task committed twice counts once" hold.
"""
from __future__ import annotations

from service import keys

# Shared by all job scripts: names, the state transition (with its indexes and end-of-life expiry)
# and task publication (with the window of service.keys.QUEUE_WINDOW_*, substituted below).
PRELUDE = r"""
local JOB, TASKS, RESULTS, TRIES, FAILURES, PLAN, IMAGE =
  KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5], KEYS[6], KEYS[7]
local job_id, now, prefix, retention = ARGV[1], ARGV[2], ARGV[3], tonumber(ARGV[4])
local TERMINAL = {done = true, failed = true, cancelled = true}

-- the job's tasks beyond its window (service.keys.job_backlog) and where they go
local BACKLOG = prefix .. ':job:' .. job_id .. ':backlog'
local BACKLOG_COUNTS = prefix .. ':q:backlog'

-- the ids of the owner's jobs with tasks in the stream or in their backlogs (service.keys.active_jobs)
local function active(stream)
  return stream .. ':active:' .. (redis.call('HGET', JOB, 'owner') or '')
end

local function drop_backlog()
  local n = redis.call('LLEN', BACKLOG)
  local stream = redis.call('HGET', JOB, 'queue_stream')
  if n > 0 then
    redis.call('HINCRBY', BACKLOG_COUNTS, stream or '', -n)
    redis.call('DEL', BACKLOG)
  end
  if stream then redis.call('SREM', active(stream), job_id) end
  redis.call('HSET', JOB, 'in_queue', 0)
end

-- the job's share of service.keys.MEM_RESERVED: taken while it is unfinished, given back at its end
local function hold_memory(terminal)
  local held = tonumber(redis.call('HGET', JOB, 'reserved') or '0')
  if terminal then
    if held > 0 then
      redis.call('DECRBY', prefix .. ':mem:reserved', held)
      redis.call('HSET', JOB, 'reserved', 0)
    end
  elseif held == 0 then
    local want = tonumber(redis.call('HGET', JOB, 'reserve') or '0')
    if want > 0 then
      redis.call('INCRBY', prefix .. ':mem:reserved', want)
      redis.call('HSET', JOB, 'reserved', want)
    end
  end
end

local function set_state(new)
  hold_memory(TERMINAL[new] or false)
  local old = redis.call('HGET', JOB, 'state')
  if old then redis.call('ZREM', prefix .. ':jobs:' .. old, job_id) end
  redis.call('HSET', JOB, 'state', new)
  local created = redis.call('HGET', JOB, 'created') or now
  redis.call('ZADD', prefix .. ':jobs:' .. new, created, job_id)
  -- the owner's unfinished jobs (service.keys.in_flight), kept with every state change
  local in_flight = prefix .. ':inflight:' .. (redis.call('HGET', JOB, 'owner') or '')
  if TERMINAL[new] then
    drop_backlog()  -- before the job hash's expiry: its queued tasks will never run
    redis.call('SREM', in_flight, job_id)
    redis.call('HSET', JOB, 'finished', now)
    if new == 'failed' then redis.call('HINCRBY', JOB, 'failed_times', 1) end  -- RETRY's check
    for i = 1, 7 do redis.call('EXPIRE', KEYS[i], retention) end
    redis.call('ZADD', prefix .. ':jobs:expiry', now + retention, job_id)  -- PRUNE_INDEXES
  else
    redis.call('SADD', in_flight, job_id)
    redis.call('ZREM', prefix .. ':jobs:expiry', job_id)  -- a retried job lives again
  end
end

-- How many of the job's tasks its priority stream may hold at once (service.keys.QUEUE_WINDOW_*):
-- the window, shared by the owner's jobs that have tasks queued there, so that owners, not jobs,
-- take turns; at least one a job, so each of them moves.
local function window(stream)
  local live = redis.call('ZCOUNT', prefix .. ':workers:live', now - WORKER_LOST_AFTER, '+inf')
  local jobs = math.max(redis.call('SCARD', active(stream)), 1)
  return math.max(math.ceil(math.max(WINDOW_MIN, WINDOW_PER_WORKER * live) / jobs), 1)
end

local function in_queue()
  return math.max(tonumber(redis.call('HGET', JOB, 'in_queue') or '0'), 0)
end

local function xadd(stream, kind, task)
  redis.call('XADD', stream, '*', 'job', job_id, 'task', task, 'kind', kind)
end

-- an entry of the job's window: counted in `in_queue`
local function add_entry(stream, kind, task)
  xadd(stream, kind, task)
  redis.call('HINCRBY', JOB, 'in_queue', 1)
end

-- Queue the tasks ARGV[first..last] of one kind: into the stream while the job's window has room,
-- the rest at the end of its backlog (fair share within a priority). A scheduling or verification
-- task (a retried one) goes straight to the control stream: one a job, and committed by its own
-- script, not COMMIT.
local function publish(stream, kind, first, last)
  if kind ~= 'pilot' and kind ~= 'final' then
    for i = first, last do xadd(stream, kind, ARGV[i]) end
    return
  end
  redis.call('HSET', JOB, 'queue_stream', stream)
  redis.call('SADD', active(stream), job_id)
  local room = window(stream) - in_queue()
  local held = 0
  for i = first, last do
    if room > 0 then
      add_entry(stream, kind, ARGV[i])
      room = room - 1
    else
      redis.call('RPUSH', BACKLOG, kind .. ' ' .. ARGV[i])
      held = held + 1
    end
  end
  if held > 0 then redis.call('HINCRBY', BACKLOG_COUNTS, stream, held) end
end

-- One of the job's entries left the stream for good (committed): the next backlog tasks take its
-- place, at the stream's tail, behind the other jobs' entries.
local function refill(stream)
  redis.call('HSET', JOB, 'in_queue', math.max(in_queue() - 1, 0))
  local room = window(stream) - in_queue()
  local moved = 0
  while room > 0 do
    local e = redis.call('LPOP', BACKLOG)
    if not e then break end
    local sp = string.find(e, ' ', 1, true)
    add_entry(stream, string.sub(e, 1, sp - 1), string.sub(e, sp + 1))
    room, moved = room - 1, moved + 1
  end
  if moved > 0 then redis.call('HINCRBY', BACKLOG_COUNTS, stream, -moved) end
  if in_queue() == 0 and redis.call('LLEN', BACKLOG) == 0 then redis.call('SREM', active(stream), job_id) end
end

-- HSET the n field/value pairs ARGV[first..first + 2n - 1] into key, 256 pairs per command (Lua's
-- unpack has a stack limit); returns the index after them. The queueing scripts write task specs
-- this way (QUEUE_FINAL's and the plan come staged: take_staged), after their guard: a stale or
-- refused caller writes nothing.
local function hset_pairs(key, first, n)
  local last = first + 2 * n - 1
  for i = first, last, 512 do
    redis.call('HSET', key, unpack(ARGV, i, math.min(i + 511, last)))
  end
  return last + 1
end

-- Put a staged hash (service.keys.job_staged) in place of key (RENAME: no copy), or add its
-- fields to key's (merge); nothing if the caller staged none.
local function take_staged(staged, key, merge)
  if redis.call('EXISTS', staged) == 0 then return end
  if not merge then
    redis.call('RENAME', staged, key)
    redis.call('PERSIST', key)
    return
  end
  local a = redis.call('HGETALL', staged)
  for i = 1, #a, 512 do redis.call('HSET', key, unpack(a, i, math.min(i + 511, #a))) end
  redis.call('DEL', staged)
end
""".replace("WINDOW_MIN", str(keys.QUEUE_WINDOW_MIN)).replace("WINDOW_PER_WORKER", str(keys.QUEUE_WINDOW_PER_WORKER)).replace(
    "WORKER_LOST_AFTER", repr(float(keys.WORKER_LOST_AFTER)))

# How many unfinished jobs an in-flight set (service.keys.in_flight) holds, once it is at `limit`
# recounted without ids whose job is gone or finished (keys deleted by hand would otherwise hold a
# place for ever). O(1) below the limit, O(limit) at it.
COUNT_IN_FLIGHT = r"""
local function count_in_flight(set, prefix, limit)
  local n = redis.call('SCARD', set)
  if n < limit then return n end
  for _, id in ipairs(redis.call('SMEMBERS', set)) do
    local st = redis.call('HGET', prefix .. ':job:' .. id, 'state')
    if not st or st == 'done' or st == 'failed' or st == 'cancelled' then redis.call('SREM', set, id) end
  end
  return redis.call('SCARD', set)
end
"""

# Create a job whose task specs are already in TASKS (with the provisional TTL SUBMIT_TTL, which
# the job's admission removes: its keys then live as long as it does), if its owner has fewer than `limit` jobs in
# flight: write the job hash, index it, queue its pilot tasks. The count and the admission are one
# script, so concurrent submissions of one owner cannot both take the last place; a refused job's
# task specs are deleted. KEYS[8] = pilot stream, KEYS[9] = index of all jobs, KEYS[10] = the
# owner's in-flight set. ARGV[5] = limit (0: none), ARGV[6] = number of hash field/value pairs that
# follow (the owner's among them), then the pairs, then the pilot task ids.
# Returns {'created', jobs in flight now} or {'full', jobs in flight} or {'exists', 0}.
CREATE_JOB = PRELUDE + COUNT_IN_FLIGHT + r"""
if redis.call('EXISTS', JOB) == 1 then return {'exists', 0} end
local limit = tonumber(ARGV[5])
local n = redis.call('SCARD', KEYS[10])
if limit > 0 then
  n = count_in_flight(KEYS[10], prefix, limit)
  if n >= limit then
    redis.call('DEL', TASKS)
    return {'full', n}
  end
end
local npairs = tonumber(ARGV[6])
for i = 7, 6 + 2 * npairs, 2 do redis.call('HSET', JOB, ARGV[i], ARGV[i + 1]) end
redis.call('HSET', JOB, 'created', now, 'stage', 'pilot')
redis.call('PERSIST', TASKS)  -- the specs' provisional TTL (service.keys.SUBMIT_TTL): the job lives on
set_state('queued')
redis.call('ZADD', KEYS[9], now, job_id)
publish(KEYS[8], 'pilot', 7 + 2 * npairs, #ARGV)
return {'created', n + 1}
"""

# The owner's jobs in flight (the API's cheap early refusal, before a scene is imported).
# KEYS[1] the owner's in-flight set; ARGV[1] key prefix, [2] limit.
IN_FLIGHT = COUNT_IN_FLIGHT + r"""
return count_in_flight(KEYS[1], ARGV[1], tonumber(ARGV[2]))
"""

# A worker starts a task: count the delivery, move a queued job to `pilot`.
# ARGV[5] = task id. Returns {job state, deliveries so far}; state 'gone' if the job expired.
START = PRELUDE + r"""
local state = redis.call('HGET', JOB, 'state')
if not state then return {'gone', 0} end
if TERMINAL[state] then return {state, 0} end
local tries = redis.call('HINCRBY', TRIES, ARGV[5], 1)
if state == 'queued' then
  set_state('pilot')
  redis.call('HSET', JOB, 'started', now)
  state = 'pilot'
end
return {state, tries}
"""

# Commit a rendered task: acknowledge its entry, store the result once (HSETNX is the idempotence
# guard), count it, and on the stage's last task move the job on: pilot -> scheduling (and queue the
# scheduling task), final -> the verification task if the plan asked for one and it has not run
# (the job's `verify` field; state stays final), else done. KEYS[8] = the entry's stream, KEYS[9] =
# control stream.
# ARGV[5] task id, [6] stage ('pilot'|'final'), [7] result bytes, [8] rays, [9] group, [10] entry id.
COMMIT = PRELUDE + r"""
local tid, stage = ARGV[5], ARGV[6]
local acked = redis.call('XACK', KEYS[8], ARGV[9], ARGV[10])
redis.call('XDEL', KEYS[8], ARGV[10])
local state = redis.call('HGET', JOB, 'state')
if not state then return 'gone' end
if TERMINAL[state] then return 'ignored' end
-- the entry's first removal (a reclaimed task's second commit finds it acknowledged) frees its
-- place in the job's window
if acked == 1 then refill(KEYS[8]) end
if redis.call('HSETNX', RESULTS, tid, ARGV[7]) == 0 then return 'duplicate' end
local done = redis.call('HINCRBY', JOB, stage .. '_done', 1)
redis.call('HINCRBY', JOB, stage .. '_rays', ARGV[8])
local total = tonumber(redis.call('HGET', JOB, stage .. '_total'))
if done ~= total then return 'committed' end
if stage == 'pilot' and state == 'pilot' then
  set_state('scheduling')
  redis.call('HSET', JOB, 'stage', 'scheduling', 'pilot_finished', now)
  -- one scheduling task id per pilot round (service.keys.schedule_task_id): 's', 's1', 's2', ...
  local rounds = tonumber(redis.call('HGET', JOB, 'pilot_rounds') or '1')
  local sid = 's'
  if rounds > 1 then sid = 's' .. (rounds - 1) end
  redis.call('XADD', KEYS[9], '*', 'job', job_id, 'task', sid, 'kind', 'schedule')
  return 'scheduling'
end
if stage == 'final' and state == 'final' then
  if redis.call('HGET', JOB, 'verify') == '1' and redis.call('HEXISTS', JOB, 'verified') == 0 then
    redis.call('HSET', JOB, 'stage', 'verify', 'final_finished', now)
    redis.call('XADD', KEYS[9], '*', 'job', job_id, 'task', 'v', 'kind', 'verify')
    return 'verifying'
  end
  set_state('done')
  return 'done'
end
return 'committed'
"""

# Whether the scheduling decision was made from the whole pilot: ARGV[i] is the number of pilot
# results it merged ('' skips the check); with the adaptive pilot a stale delivery of an earlier
# round's scheduling task could otherwise plan from part of a later round.
WHOLE_PILOT = r"""
local function whole_pilot(seen)
  if seen == '' then return true end
  return redis.call('HGET', JOB, 'pilot_total') == seen and redis.call('HGET', JOB, 'pilot_done') == seen
end
"""

# The scheduling task's commit: exactly once per job (state must be `scheduling`, final_total
# unset, the plan made from the whole pilot), then, and only then, write the plan and the final
# task specs, record the plan's totals and queue the final tasks. The writes are behind the guard
# because a stale delivery (its lease lapsed, another worker scheduled the job since) or one whose
# job was cancelled meanwhile must change nothing: specs written before the guard overwrote queued
# tasks' specs, and a plan written after the job ended lost the retention's TTL.
# The plan and the specs come staged (service.keys.job_staged): the script puts them in place
# after the guard, or deletes them.
# KEYS[8] = control stream (the entry's), KEYS[9] = the job's priority stream, KEYS[10] = the
# staged plan, KEYS[11] = the staged specs (task id -> spec).
# ARGV[5] group, [6] entry id, [7] predicted final rays, [8] predicted error ('' if none),
# [9] '1' if the final stage is to be verified (renderer.verify), [10] pilot results the plan
# merged ('' : unchecked), then the final task ids in queueing order.
QUEUE_FINAL = PRELUDE + WHOLE_PILOT + r"""
redis.call('XACK', KEYS[8], ARGV[5], ARGV[6])
redis.call('XDEL', KEYS[8], ARGV[6])
local state = redis.call('HGET', JOB, 'state')
if state ~= 'scheduling' or redis.call('HEXISTS', JOB, 'final_total') == 1
   or not whole_pilot(ARGV[10]) then
  redis.call('DEL', KEYS[10], KEYS[11])
  return 0
end
redis.call('DEL', PLAN)
take_staged(KEYS[10], PLAN, false)
take_staged(KEYS[11], TASKS, true)
local i = 11
local n = #ARGV - i + 1
redis.call('HSET', JOB, 'final_total', n, 'final_done', 0, 'final_rays', 0,
           'final_predicted_rays', ARGV[7], 'scheduled', now, 'stage', 'final', 'verify', ARGV[9])
if ARGV[8] ~= '' then redis.call('HSET', JOB, 'predicted_error', ARGV[8]) end
if n == 0 then set_state('done') return 1 end
set_state('final')
publish(KEYS[9], 'final', i, #ARGV)
return 1
"""

# The scheduling task's other commit: the pilot is too small (renderer.pilot_rounds.more_pilot), so one
# more pilot round is queued (its specs written here, behind the guard, as QUEUE_FINAL's: ids
# continuing p<n>), exactly once per
# round: state `scheduling`, final_total unset and pilot_total = pilot_done = the results the
# decision merged (a second delivery of the same round's task, or a stale one of an earlier
# round, finds pilot_total grown or the state `pilot` and does nothing). The job goes back to
# `pilot`, pilot_total grows by the round's tasks, pilot_rounds counts the round (its last commit
# queues the scheduling task s<rounds - 1>: a fresh id, so TRIES does not add up deliveries of
# several rounds toward MAX_DELIVERIES).
# KEYS[8] = control stream (the entry's), KEYS[9] = the job's priority stream.
# ARGV[5] group, [6] entry id, [7] pilot results the decision merged, [8] ns, then ns (task id,
# spec) pairs, then the round's task ids.
QUEUE_PILOT = PRELUDE + WHOLE_PILOT + r"""
redis.call('XACK', KEYS[8], ARGV[5], ARGV[6])
redis.call('XDEL', KEYS[8], ARGV[6])
local state = redis.call('HGET', JOB, 'state')
local first = 9 + 2 * tonumber(ARGV[8])
local n = #ARGV - first + 1
if n == 0 or state ~= 'scheduling' or redis.call('HEXISTS', JOB, 'final_total') == 1
   or not whole_pilot(ARGV[7]) then return 0 end
hset_pairs(TASKS, 9, tonumber(ARGV[8]))
local rounds = tonumber(redis.call('HGET', JOB, 'pilot_rounds') or '1') + 1
redis.call('HINCRBY', JOB, 'pilot_total', n)
redis.call('HSET', JOB, 'pilot_rounds', rounds, 'stage', 'pilot')
set_state('pilot')
publish(KEYS[9], 'pilot', first, #ARGV)
return 1
"""

# The verification task's commit: exactly once per job (state `final`, stage `verify`, `verified`
# unset), then write the top-up tasks' specs (behind the guard, as QUEUE_FINAL's: a stale
# delivery that merged some top-up results would otherwise overwrite queued top-up specs), record
# the verdict and queue them as more final tasks, or finish the job if there are none. KEYS[8] =
# control stream (the entry's), KEYS[9] = the job's priority stream. ARGV[5] group, [6] entry id,
# [7] the change of the job's predicted final rays (the top-up's, less the part of a two-round
# plan its first round left out), [8] the verdict (JSON), [9] ns, then ns (task id, spec) pairs,
# then the top-up task ids.
QUEUE_TOPUP = PRELUDE + r"""
redis.call('XACK', KEYS[8], ARGV[5], ARGV[6])
redis.call('XDEL', KEYS[8], ARGV[6])
local state = redis.call('HGET', JOB, 'state')
if state ~= 'final' or redis.call('HGET', JOB, 'stage') ~= 'verify'
   or redis.call('HEXISTS', JOB, 'verified') == 1 then return 0 end
local first = hset_pairs(TASKS, 10, tonumber(ARGV[9]))
local n = #ARGV - first + 1
redis.call('HSET', JOB, 'verified', now, 'verdict', ARGV[8], 'stage', 'final')
redis.call('HINCRBY', JOB, 'final_total', n)
redis.call('HINCRBY', JOB, 'final_predicted_rays', ARGV[7])
if n == 0 then set_state('done') return 1 end
publish(KEYS[9], 'final', first, #ARGV)
return 1
"""

# A task raised (or was delivered too often): record the failure per worker, then either re-queue
# it or dead-letter it and fail the job with the error text.
# KEYS[8] = the entry's stream, KEYS[9] = dead-letter stream.
# ARGV[5] task id, [6] group, [7] entry id, [8] worker ('' if none), [9] error, [10] kind,
# [11] max deliveries, [12] max failing workers, [13] '1' to dead-letter unconditionally, '2'
# the same for a refusal (a plan over the job's limits: the error is the job's, told as it is, not
# as a poison task's), [14] the failing consumer. A failure by a consumer that no longer holds the entry (its lease
# lapsed and another worker took the task over, or committed it) is recorded and returns 'lost':
# the holder decides, and re-queueing a task another worker is rendering would run it twice and
# spend two of its deliveries at once.
FAIL_TASK = PRELUDE + r"""
local tid = ARGV[5]
local p = redis.call('XPENDING', KEYS[8], ARGV[6], ARGV[7], ARGV[7], 1)
local held = #p > 0 and p[1][2] == ARGV[14]
if held then
  redis.call('XACK', KEYS[8], ARGV[6], ARGV[7])
  redis.call('XDEL', KEYS[8], ARGV[7])
end
local state = redis.call('HGET', JOB, 'state')
if not state or TERMINAL[state] then return 'ignored' end
local raw = redis.call('HGET', FAILURES, tid)
local failures = {}
if raw then failures = cjson.decode(raw) end
if ARGV[8] ~= '' then failures[ARGV[8]] = ARGV[9] end
redis.call('HSET', FAILURES, tid, cjson.encode(failures))
if not held then return 'lost' end
local nworkers = 0
for _ in pairs(failures) do nworkers = nworkers + 1 end
local tries = tonumber(redis.call('HGET', TRIES, tid)) or 0
if ARGV[13] ~= '0' or nworkers >= tonumber(ARGV[12]) or tries >= tonumber(ARGV[11]) then
  local msg = ARGV[9]
  if ARGV[13] ~= '2' then
    msg = 'task ' .. tid .. ' dead-lettered after ' .. tries .. ' deliveries and failures on '
          .. nworkers .. ' worker(s): ' .. msg
  end
  redis.call('XADD', KEYS[9], 'MAXLEN', '~', '10000', '*', 'job', job_id, 'task', tid,
             'kind', ARGV[10], 'deliveries', tries, 'workers', nworkers, 'error', msg)
  redis.call('HSET', JOB, 'error', msg)
  set_state('failed')
  return 'dead'
end
redis.call('XADD', KEYS[8], '*', 'job', job_id, 'task', tid, 'kind', ARGV[10])
return 'retry'
"""

# Cancel (or any guarded transition): ARGV[5] new state, ARGV[6] comma-separated allowed states.
# A cancelled job's heavy keys (task specs, results, plan, image cache: ~1 kB per pixel, see
# service/capacity.py) are deleted at once: it can never run again (only a failed job can be
# retried), and cancelling is how the 507 tells a user to free room. Its record (the job hash,
# tries, failures) stays for the retention. Workers rendering one of its tasks find it terminal
# at their next checkpoint or commit, and stop.
# ARGV[7]: the request's token ('' for none). The script may run twice for one request: redis-py
# sends a command again when the reply was lost to a connection error (service/redis_conn.py), and
# the second run found the job already cancelled and refused it, so the API answered 409 to a
# cancel that had worked. The token is stored with the transition; a run that finds its own
# token there answers as the first run did, and changes nothing.
# Returns {1, old} on success, {0, old} if refused, {0, false} if the job does not exist.
TRANSITION = PRELUDE + r"""
local state = redis.call('HGET', JOB, 'state')
if not state then return {0, false} end
if ARGV[7] ~= '' and redis.call('HGET', JOB, 'transition_token') == ARGV[7] then
  return {1, redis.call('HGET', JOB, 'transition_from')}
end
if not string.find(',' .. ARGV[6] .. ',', ',' .. state .. ',', 1, true) then return {0, state} end
set_state(ARGV[5])
if ARGV[7] ~= '' then redis.call('HSET', JOB, 'transition_token', ARGV[7], 'transition_from', state) end
if ARGV[5] == 'cancelled' then redis.call('DEL', TASKS, RESULTS, PLAN, IMAGE) end
return {1, state}
"""

# Retry a failed job: clear its failure history, keep the committed results, re-queue the missing
# tasks of the stage it failed in, if its owner has fewer than `limit` jobs in flight (the job
# comes back in flight: the count and the re-admission are one step, as CREATE_JOB's).
# KEYS[8] = stream for those tasks.
# ARGV[5] stage ('pilot'|'scheduling'|'final'), ARGV[6] task kind, ARGV[7] limit (0: none),
# ARGV[8] the request's token ('' for none: as TRANSITION's, a second run of one request answers
# as its first), ARGV[9] the job's `failed_times` (how often it has failed) as the caller read it
# with the job failed ('' if it was not), ARGV[10..] task ids. The caller works out the stage and the task ids from that
# read: a job that failed since (or failed again) has other ones, and re-queueing those read
# before left it with nothing queued, stuck in its stage (a QA sweep, session 27), so the script
# answers {3, state} and the caller reads the job again. Returns {1, old state}, {0, state} (not
# failed), {2, jobs in flight} or {3, 'failed'} (read again).
RETRY = PRELUDE + COUNT_IN_FLIGHT + r"""
local state = redis.call('HGET', JOB, 'state')
if state and ARGV[8] ~= '' and redis.call('HGET', JOB, 'retry_token') == ARGV[8] then return {1, 'failed'} end
if state ~= 'failed' then return {0, state or false} end
if ARGV[9] == '' or (redis.call('HGET', JOB, 'failed_times') or '0') ~= ARGV[9] then
  return {3, state}
end
local limit = tonumber(ARGV[7])
if limit > 0 then
  local n = count_in_flight(prefix .. ':inflight:' .. (redis.call('HGET', JOB, 'owner') or ''), prefix, limit)
  if n >= limit then return {2, n} end
end
redis.call('DEL', TRIES, FAILURES)
redis.call('HDEL', JOB, 'error', 'finished')
for i = 1, 7 do redis.call('PERSIST', KEYS[i]) end
set_state(ARGV[5])
if ARGV[8] ~= '' then redis.call('HSET', JOB, 'retry_token', ARGV[8]) end
publish(KEYS[8], ARGV[6], 10, #ARGV)
return {1, state}
"""

# Take the ids of jobs whose keys have expired out of the job indexes (service.keys.JOBS_EXPIRY).
# A job whose hash is still there (its expiry set anew, or the caller's clock ahead of Redis's) is
# scored again by its remaining TTL. ARGV[1] prefix, [2] now (unix seconds), [3] at most this many.
# Returns how many ids were taken out of the indexes.
PRUNE_INDEXES = r"""
local prefix, now = ARGV[1], tonumber(ARGV[2])
local expiry = prefix .. ':jobs:expiry'
local pruned = 0
for _, id in ipairs(redis.call('ZRANGEBYSCORE', expiry, '-inf', now, 'LIMIT', 0, tonumber(ARGV[3]))) do
  local ttl = redis.call('TTL', prefix .. ':job:' .. id)
  if ttl == -2 then
    redis.call('ZREM', prefix .. ':jobs', id)
    for _, state in ipairs({'done', 'failed', 'cancelled'}) do
      redis.call('ZREM', prefix .. ':jobs:' .. state, id)
    end
    redis.call('ZREM', expiry, id)
    pruned = pruned + 1
  elseif ttl > 0 then
    redis.call('ZADD', expiry, now + ttl, id)
  else
    redis.call('ZREM', expiry, id)  -- no expiry: not finished
  end
end
return pruned
"""

# Lease renewal: reset the entry's idle time (XCLAIM ... JUSTID does not count a delivery) only if
# this consumer still owns it. Returns 1 renewed, 0 owned by another consumer, -1 not pending (it
# was committed by someone). KEYS[1] stream; ARGV[1] group, [2] consumer, [3] entry id.
RENEW = r"""
local p = redis.call('XPENDING', KEYS[1], ARGV[1], ARGV[3], ARGV[3], 1)
if #p == 0 then return -1 end
if p[1][2] ~= ARGV[2] then return 0 end
redis.call('XCLAIM', KEYS[1], ARGV[1], ARGV[2], 0, ARGV[3], 'JUSTID')
return 1
"""

# Hand a task back at once (SIGTERM): if still ours, acknowledge the entry and queue the task again
# as a new entry (wakes blocked readers, fresh delivery count), and do not count the delivery: a
# started one (ARGV[7] '1') gives back the try START counted; one never started (an extra entry a
# multi-stream read returned) counted none, and uncounting would take a try from an earlier one.
# KEYS[1] stream, KEYS[2] tries hash; ARGV[1] group, [2] consumer, [3] entry id, [4] job, [5] task,
# [6] kind, [7] '1' if START counted this delivery.
HANDBACK = r"""
local p = redis.call('XPENDING', KEYS[1], ARGV[1], ARGV[3], ARGV[3], 1)
if #p == 0 or p[1][2] ~= ARGV[2] then return 0 end
redis.call('XACK', KEYS[1], ARGV[1], ARGV[3])
redis.call('XDEL', KEYS[1], ARGV[3])
redis.call('XADD', KEYS[1], '*', 'job', ARGV[4], 'task', ARGV[5], 'kind', ARGV[6])
if ARGV[7] == '1' and redis.call('HEXISTS', KEYS[2], ARGV[5]) == 1 then
  redis.call('HINCRBY', KEYS[2], ARGV[5], -1)
end
return 1
"""

# A worker process died holding this entry (its pool saw the child exit without being told to:
# a task that crashes its process). If the entry is still pending for the dead consumer, record the
# crash in the task's failures (the dead-letter message then says the task crashes its worker,
# instead of "no error recorded") and set the entry's idle time to the lease, so the next reclaim
# scan takes it at once: the process is known dead, the lease has nothing left to wait for. The
# delivery was already counted by START, so a task that crashes every worker still reaches
# MAX_DELIVERIES and the dead letter. All crashes of a task share one failures field ('crash'),
# keeping the dead-letter message one line however many workers died.
# KEYS[1] stream, KEYS[2] job hash, KEYS[3] the job's failures hash; ARGV[1] group, [2] dead
# consumer, [3] entry id, [4] task id, [5] how it died, [6] lease (ms). Returns 1 recorded, 0 not.
RECORD_CRASH = r"""
local p = redis.call('XPENDING', KEYS[1], ARGV[1], ARGV[3], ARGV[3], 1)
if #p == 0 or p[1][2] ~= ARGV[2] then return 0 end
redis.call('XCLAIM', KEYS[1], ARGV[1], ARGV[2], 0, ARGV[3], 'IDLE', ARGV[6], 'JUSTID')
local state = redis.call('HGET', KEYS[2], 'state')
if not state or state == 'done' or state == 'failed' or state == 'cancelled' then return 0 end
local raw = redis.call('HGET', KEYS[3], ARGV[4])
local failures = {}
if raw then failures = cjson.decode(raw) end
failures['crash'] = 'the task crashed its worker process (last: ' .. ARGV[5] .. ')'
redis.call('HSET', KEYS[3], ARGV[4], cjson.encode(failures))
return 1
"""
