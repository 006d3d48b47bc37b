-- Shared by every ledger script (prepended to each by farm/scheduler/ledger.py).
--
-- ARGV[1] is the key prefix, ARGV[2] the approximate length cap of each run's event
-- stream; a script's own arguments start at ARGV[3]. Time is the Redis server's clock
-- (TIME), so leases do not depend on the clocks of the worker hosts. Key names are
-- built here from the prefix, which ties the ledger to one Redis instance (not
-- Redis Cluster); that is the deployment the farm documents.
local P = ARGV[1]
local MAXLEN = ARGV[2]
local T = redis.call('TIME')
local NOW = tonumber(T[1]) * 1000 + math.floor(tonumber(T[2]) / 1000)

local function jkey(id) return P .. ':job:' .. id end
local function rkey(run, suffix) return P .. ':run:' .. run .. ':' .. suffix end
local LEASES = P .. ':leases'
-- Queued jobs waiting out a retry back-off, scored by when they may run again.
local RETRIES = P .. ':retries'
-- Until when expired leases are not taken away (set after an outage of the ledger).
local REAP_HOLD = P .. ':reap_hold_until'

-- True while the reaping of expired leases is held back after an outage: owners whose
-- heartbeats failed while the ledger was unreachable get one lease to renew.
local function reap_held()
  return tonumber(redis.call('GET', REAP_HOLD) or '0') > NOW
end

-- Append one entry to the run's event history. Extra fields come as name, value pairs.
local function event(run, id, kind, extra)
  local args = {rkey(run, 'events'), 'MAXLEN', '~', MAXLEN, '*', 'job', id, 'type', kind, 'ts', NOW}
  if extra then
    for i = 1, #extra do args[#args + 1] = tostring(extra[i]) end
  end
  redis.call('XADD', unpack(args))
end

-- Change a job's state and keep the per-state indexes and counters in step.
-- ``group`` is "<split>/<sequence>", for per-sequence counts.
-- The run's gt_suspect index holds the succeeded jobs whose hash says gt_suspect '1'
-- (set by complete before it moves the job): kept here, where every transition
-- passes, so leaving 'succeeded' (exclusion; then a re-queue and a new completion)
-- always takes a job out and only its latest completion decides.
local function move(id, run, group, from, to)
  local counts = rkey(run, 'counts')
  redis.call('HSET', jkey(id), 'state', to, 'updated_at', NOW)
  if from then
    redis.call('ZREM', rkey(run, 'st:' .. from), id)
    redis.call('HINCRBY', counts, from, -1)
    redis.call('HINCRBY', counts, group .. '|' .. from, -1)
  end
  redis.call('ZADD', rkey(run, 'st:' .. to), NOW, id)
  redis.call('HINCRBY', counts, to, 1)
  redis.call('HINCRBY', counts, group .. '|' .. to, 1)
  if from == 'succeeded' then redis.call('ZREM', rkey(run, 'gt_suspect'), id) end
  if to ~= 'queued' then
    redis.call('ZREM', RETRIES, id)
    redis.call('HDEL', jkey(id), 'retry_at')
  end
  if to == 'succeeded' and redis.call('HGET', jkey(id), 'gt_suspect') == '1' then
    redis.call('ZADD', rkey(run, 'gt_suspect'), NOW, id)
  end
end

-- Close the current attempt record (the last entry of the job's attempt list).
local function finish_attempt(id, fields)
  local akey = jkey(id) .. ':attempts'
  local raw = redis.call('LINDEX', akey, -1)
  if not raw then return end
  local a = cjson.decode(raw)
  for name, value in pairs(fields) do a[name] = value end
  a['ended_at'] = NOW
  redis.call('LSET', akey, -1, cjson.encode(a))
end

-- End the ownership of the current attempt: the token is fenced off from now on.
local function end_ownership(id)
  local k = jkey(id)
  local cur = redis.call('HMGET', k, 'token', 'owner')
  if cur[1] then redis.call('HSET', k, 'last_token', cur[1]) end
  if cur[2] then redis.call('HSET', k, 'last_owner', cur[2]) end
  redis.call('HDEL', k, 'token', 'owner', 'lease_deadline')
  redis.call('ZREM', LEASES, id)
end

-- A running attempt was lost (lease expired, worker gone): an infrastructure failure.
-- Back to the queue, unless the job has been lost ``lost_cap`` times.
local function lose(id, run, group, cls, msg, lost_cap)
  local k = jkey(id)
  local lost = redis.call('HINCRBY', k, 'infra_failures', 1)
  finish_attempt(id, {outcome = 'lost', failure_class = cls, message = msg, infrastructure = true})
  end_ownership(id)
  local to = 'queued'
  if lost >= lost_cap then
    to = 'failed'
    redis.call('HSET', k, 'failure_class', cls, 'flag', 'lost_too_often', 'finished_at', NOW,
      'message', 'lost ' .. lost .. ' times (lost_too_often); last: ' .. msg)
  else
    redis.call('HSET', k, 'queued_at', NOW)
  end
  move(id, run, group, 'running', to)
  event(run, id, 'lost', {'from', 'running', 'to', to, 'failure_class', cls, 'message', msg})
  return to
end

-- HSET the fields of a flat table (decoded JSON; values written as strings) on hash ``k``,
-- then the name, value pairs of ``extra`` if given; no call when there is nothing to set.
local function set_fields(k, fields, extra)
  local args = {k}
  for name, value in pairs(fields) do
    args[#args + 1] = name
    args[#args + 1] = tostring(value)
  end
  if extra then
    for i = 1, #extra do args[#args + 1] = extra[i] end
  end
  if #args > 1 then redis.call('HSET', unpack(args)) end
end

-- Create a job unless it exists. ``fields`` is a flat JSON object of strings and must
-- hold 'run' and 'group'. Returns true when the job was created.
local function add_job(id, fields_json, state)
  local k = jkey(id)
  if redis.call('EXISTS', k) == 1 then return false end
  local f = cjson.decode(fields_json)
  set_fields(k, f, {'created_at', NOW, 'attempts', 0})
  local run, group = f['run'], f['group']
  redis.call('ZADD', rkey(run, 'jobs'), 0, id)
  redis.call('HINCRBY', rkey(run, 'counts'), 'total', 1)
  move(id, run, group, false, state)
  if state == 'queued' then
    redis.call('HSET', k, 'queued_at', NOW)
  end
  event(run, id, 'planned', {'to', state, 'previous', f['previous'] or ''})
  return true
end
