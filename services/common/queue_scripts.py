"""Lua scripts of the job queue (``services.common.queue``): every state change is one script.

Each job-state script is prefixed with ``PRELUDE`` (helpers: ``settle`` acks and deletes a stream
entry, ``publish`` updates the status counts and publishes the event, ``bury`` moves a job to the
dead-letter stream). KEYS and ARGV layouts are given above each script.
"""

from __future__ import annotations

__all__ = [
    "CANCEL",
    "FAIL",
    "HEARTBEAT",
    "PRELUDE",
    "PROGRESS",
    "RECLAIM",
    "RELEASE",
    "START",
    "SUBMIT",
    "SUCCEED",
]

# KEYS: job hash, counts, stream, dead stream, index.  ARGV: event channel, group, now, ...
PRELUDE = """
local job, counts, stream, dead, index = KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5]
local chan, group, now = ARGV[1], ARGV[2], ARGV[3]
local function move(old, new)
  if old then redis.call('HINCRBY', counts, old, -1) end
  redis.call('HINCRBY', counts, new, 1)
  redis.call('HSET', job, 'status', new, 'updated_at', now)
end
local function emit()
  local f = redis.call('HMGET', job, 'id', 'kind', 'status', 'progress', 'message', 'attempts')
  local ev = cjson.encode({job_id = f[1], kind = f[2], status = f[3], progress = tonumber(f[4]),
    message = f[5], attempts = tonumber(f[6]), time = tonumber(now)})
  redis.call('PUBLISH', chan, ev)
  redis.call('PUBLISH', chan .. ':' .. f[1], ev)
end
local function ack(msg) redis.call('XACK', stream, group, msg); redis.call('XDEL', stream, msg) end
local function settle(msg)  -- ack an entry unless it is the live entry of an active job
  local st, cur = unpack(redis.call('HMGET', job, 'status', 'msg'))
  if not (cur == msg and (st == 'queued' or st == 'running')) then ack(msg) end
end
local function bury(err)
  local f = redis.call('HMGET', job, 'id', 'kind', 'attempts', 'payload', 'status', 'msg')
  redis.call('XADD', dead, '*', 'job', f[1], 'kind', f[2], 'attempts', f[3], 'error', err, 'payload', f[4])
  redis.call('HSET', job, 'error', err, 'finished_at', now)
  move(f[5], 'dead'); ack(f[6]); emit()
end
"""

SUBMIT = """
if redis.call('EXISTS', job) == 1 then return 0 end
local msg = redis.call('XADD', stream, '*', 'job', ARGV[4])
redis.call('HSET', job, 'id', ARGV[4], 'kind', ARGV[5], 'payload', ARGV[6], 'max_attempts', ARGV[7],
  'attempts', 0, 'progress', 0, 'message', '', 'created_at', now, 'msg', msg)
redis.call('ZADD', index, now, ARGV[4])
move(false, 'queued'); emit()
return 1
"""

START = """
local msg, consumer = ARGV[4], ARGV[5]
local st, cur, attempts, maxa, who = unpack(redis.call('HMGET', job, 'status', 'msg', 'attempts',
  'max_attempts', 'worker'))
if not st then ack(msg); return {'missing'} end
if cur ~= msg or (st ~= 'queued' and st ~= 'running') then settle(msg); return {'skip'} end
attempts = tonumber(attempts)
if st == 'running' then  -- re-claimed: the worker of the previous attempt stopped heartbeating
  local err = 'worker ' .. (who or '?') .. ' stopped heartbeating during attempt ' .. attempts
  if attempts >= tonumber(maxa) then bury(err); return {'dead'} end
  redis.call('HSET', job, 'error', err)
end
redis.call('HSET', job, 'attempts', attempts + 1, 'worker', consumer, 'started_at', now,
  'progress', 0, 'message', '')
move(st, 'running'); emit()
return {'run', redis.call('HGETALL', job)}
"""

# ARGV[4..6]: entry id, attempt, result.  A stale attempt (released, re-claimed) is refused.
SUCCEED = """
local msg = ARGV[4]
local st, cur = unpack(redis.call('HMGET', job, 'status', 'msg'))
if st ~= 'running' or cur ~= msg then settle(msg); return 0 end
redis.call('HSET', job, 'result', ARGV[6], 'progress', 1, 'finished_at', now)
move('running', 'succeeded'); ack(msg); emit()
return 1
"""

# ARGV[4..7]: entry id, attempt, error, permanent ('1' or '0').
FAIL = """
local msg = ARGV[4]
local st, attempts, maxa, cur = unpack(redis.call('HMGET', job, 'status', 'attempts', 'max_attempts', 'msg'))
if st ~= 'running' or cur ~= msg or tonumber(attempts) ~= tonumber(ARGV[5]) then
  settle(msg); return 'stale'
end
if ARGV[7] == '1' then
  redis.call('HSET', job, 'error', ARGV[6], 'finished_at', now)
  move(st, 'failed'); ack(msg); emit()
  return 'failed'
end
if tonumber(attempts) >= tonumber(maxa) then bury(ARGV[6]); return 'dead' end
local new = redis.call('XADD', stream, '*', 'job', redis.call('HGET', job, 'id'))
redis.call('HSET', job, 'error', ARGV[6], 'msg', new)
move(st, 'queued'); ack(msg); emit()
return 'retry'
"""

# ARGV[4..7]: entry id, attempt, reason.  Give a delivered entry back without using an attempt: the
# worker is stopping (SIGTERM) or lost Redis mid-job. A running attempt is un-counted and re-queued
# as a new entry; a delivered but not yet started entry is re-queued as is.
RELEASE = """
local msg = ARGV[4]
local st, cur, attempts = unpack(redis.call('HMGET', job, 'status', 'msg', 'attempts'))
if cur ~= msg or (st ~= 'queued' and st ~= 'running') then settle(msg); return 0 end
if st == 'running' and tonumber(attempts) ~= tonumber(ARGV[5]) then return 0 end
local new = redis.call('XADD', stream, '*', 'job', redis.call('HGET', job, 'id'))
redis.call('HSET', job, 'msg', new)
if st == 'running' then
  redis.call('HSET', job, 'attempts', tonumber(attempts) - 1, 'message', ARGV[6])
  move(st, 'queued')
end
ack(msg); emit()
return 1
"""

PROGRESS = """
local st, attempts = unpack(redis.call('HMGET', job, 'status', 'attempts'))
if st ~= 'running' or tonumber(attempts) ~= tonumber(ARGV[4]) then return 0 end
redis.call('HSET', job, 'progress', ARGV[5], 'message', ARGV[6], 'updated_at', now)
emit()
return 1
"""

CANCEL = """
local st, cur = unpack(redis.call('HMGET', job, 'status', 'msg'))
if st ~= 'queued' and st ~= 'running' then return 0 end
redis.call('HSET', job, 'finished_at', now)
move(st, 'cancelled')
if st == 'queued' then redis.call('XDEL', stream, cur) end  -- if already delivered, start acks it
emit()
return 1
"""

# KEYS: stream, job hash.  ARGV: group, consumer, entry id, attempt.  1: ours and current.
HEARTBEAT = """
if #redis.call('XPENDING', KEYS[1], ARGV[1], ARGV[3], ARGV[3], 1, ARGV[2]) == 0 then return 0 end
redis.call('XCLAIM', KEYS[1], ARGV[1], ARGV[2], 0, ARGV[3], 'JUSTID')
local st, attempts = unpack(redis.call('HMGET', KEYS[2], 'status', 'attempts'))
if st ~= 'running' or tonumber(attempts) ~= tonumber(ARGV[4]) then return 0 end
return 1
"""

# KEYS: stream.  ARGV: group, consumer, min idle ms, count.  Returns {{entry id, job id}, ...}.
RECLAIM = """
local r = redis.call('XAUTOCLAIM', KEYS[1], ARGV[1], ARGV[2], ARGV[3], '0-0', 'COUNT', ARGV[4], 'JUSTID')
local out = {}
for _, id in ipairs(r[2]) do
  local e = redis.call('XRANGE', KEYS[1], id, id)
  if #e == 0 then redis.call('XACK', KEYS[1], ARGV[1], id) else out[#out + 1] = {id, e[1][2][2]} end
end
return out
"""
