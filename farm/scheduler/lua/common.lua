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

-- How many failed attempts (events 'failed', 'retry', 'lost') each run keeps in its own
-- stream, newest last, next to the whole history: what an overview lists as the
-- recent failures, read in one XREVRANGE instead of a scan back through the history.
local FAILURES_KEPT = '1000'

-- Append one entry to the run's event history. Extra fields come as name, value pairs.
-- A failed attempt goes to the run's failure stream too, under the same entry id.
local function event(run, id, kind, extra)
  local args = {rkey(run, 'events'), 'MAXLEN', '~', MAXLEN, '*', 'job', id, 'type', kind, 'ts', NOW}
  if extra then
    for i = 1, #extra do args[#args + 1] = tostring(extra[i]) end
  end
  local eid = redis.call('XADD', unpack(args))
  if kind == 'failed' or kind == 'retry' or kind == 'lost' then
    args[1], args[4], args[5] = rkey(run, 'failures'), FAILURES_KEPT, eid
    -- pcall: an id at or below the stream's last (a history deleted by hand) must not
    -- fail the transition half-way; the failure list just misses that entry.
    redis.pcall('XADD', unpack(args))
  end
end

-- The run's counters beyond jobs by state (so that an overview at 100,000 jobs reads
-- these, never every job). Each job's hash keeps, in 'tally', what it adds to them
-- ([frames done, frames expected, ground-truth suspect 0/1, failure or exclusion key]),
-- so a transition takes its old share off and adds the new one:
--   <run>:tally              fd, fe (the run's frames done / expected, as farm status
--                            counts them), <group>|fd, <group>|fe, <group>|gt; and
--                            'counted' = every job of the run is in the counters
--   <run>:failed_by_class    failure class -> failed jobs ('unknown' without one)
--   <run>:excluded_by_reason exclusion reason -> excluded jobs
--   <run>:done_frames        second (epoch s) -> frames of the jobs that entered
--                            'succeeded' in that second and are still there, kept an
--                            hour (throughput over a recent window)
-- Frames count as the overview always did: a succeeded video its frames_done; a job
-- still to run (planned, queued) its frames_expected; a running one its frames_done of
-- max(frames_expected, frames_done); failed and excluded jobs nothing.
local DONE_FRAMES_KEEP_S = 3600

local function int0(v)
  local n = tonumber(v)
  if n == nil or n ~= math.floor(n) then return 0 end
  return n
end

local function share_of(state, fd, fe, gt, fc, xr)
  fd, fe = int0(fd), int0(fe)
  if state == 'succeeded' then return fd, fd, (gt == '1') and 1 or 0, '' end
  if state == 'running' then return fd, math.max(fe, fd), 0, '' end
  if state == 'planned' or state == 'queued' then return 0, fe, 0, '' end
  if state == 'failed' then return 0, 0, 0, 'f' .. ((fc and fc ~= '') and fc or 'unknown') end
  if state == 'excluded' then return 0, 0, 0, 'x' .. ((xr and xr ~= '') and xr or 'unknown') end
  return 0, 0, 0, ''
end

local function bump_reason(run, x, by)
  local key = rkey(run, string.sub(x, 1, 1) == 'f' and 'failed_by_class' or 'excluded_by_reason')
  local name = string.sub(x, 2)
  if redis.call('HINCRBY', key, name, by) == 0 then redis.call('HDEL', key, name) end
end

-- Frames of the jobs that entered 'succeeded' at ``at_ms`` (negative: left it again).
local function bump_done_frames(run, at_ms, frames)
  if frames == 0 then return end
  local b, nowb = math.floor(at_ms / 1000), math.floor(NOW / 1000)
  if b < nowb - DONE_FRAMES_KEEP_S then return end -- pruned, or about to be
  local key = rkey(run, 'done_frames')
  if redis.call('HINCRBY', key, b, frames) == 0 then redis.call('HDEL', key, b) end
  if frames < 0 then return end
  local t = rkey(run, 'tally')
  if tonumber(redis.call('HGET', t, 'done_frames_pruned') or '0') < nowb - DONE_FRAMES_KEEP_S - 60 then
    for _, f in ipairs(redis.call('HKEYS', key)) do
      if tonumber(f) < nowb - DONE_FRAMES_KEEP_S then redis.call('HDEL', key, f) end
    end
    redis.call('HSET', t, 'done_frames_pruned', nowb - DONE_FRAMES_KEEP_S)
  end
end

-- Bring the job's share of the run's counters up to date with its hash, in ``state``.
-- ``left_at``: it just left 'succeeded', which it had entered then (ms);
-- ``entered_at``: it is in 'succeeded' since then and was not counted there yet.
local function recount(id, run, group, state, left_at, entered_at)
  local k = jkey(id)
  local h = redis.call('HMGET', k, 'frames_done', 'frames_expected', 'gt_suspect',
    'failure_class', 'exclude_reason', 'tally')
  local fd, fe, gt, x = share_of(state, h[1], h[2], h[3], h[4], h[5])
  local o = {0, 0, 0, ''}
  if h[6] then o = cjson.decode(h[6]) end
  local t = rkey(run, 'tally')
  if fd ~= o[1] then
    redis.call('HINCRBY', t, 'fd', fd - o[1])
    redis.call('HINCRBY', t, group .. '|fd', fd - o[1])
  end
  if fe ~= o[2] then
    redis.call('HINCRBY', t, 'fe', fe - o[2])
    redis.call('HINCRBY', t, group .. '|fe', fe - o[2])
  end
  if gt ~= o[3] then redis.call('HINCRBY', t, group .. '|gt', gt - o[3]) end
  if x ~= o[4] then
    if o[4] ~= '' then bump_reason(run, o[4], -1) end
    if x ~= '' then bump_reason(run, x, 1) end
  end
  if left_at then bump_done_frames(run, left_at, -o[1]) end
  if entered_at then bump_done_frames(run, entered_at, fd) end
  local enc = cjson.encode({fd, fe, gt, x})
  if enc ~= h[6] then redis.call('HSET', k, 'tally', enc) end
end

-- Change a job's state and keep the per-state indexes and counters in step.
-- ``group`` is "<split>/<sequence>", for per-sequence counts.
-- The run's gt_suspect index holds the succeeded jobs whose hash says gt_suspect '1'
-- (set by complete before it moves the job): kept here, where every transition
-- passes, so leaving 'succeeded' (exclusion; then a re-queue and a new completion)
-- always takes a job out and only its latest completion decides.
local function move(id, run, group, from, to)
  local counts = rkey(run, 'counts')
  local left_at = nil
  if from == 'succeeded' then
    left_at = tonumber(redis.call('ZSCORE', rkey(run, 'st:succeeded'), id))
  end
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
  recount(id, run, group, to, left_at, to == 'succeeded' and NOW or nil)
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
  if redis.call('EXISTS', rkey(run, 'jobs')) == 0 then
    -- The run's first job: its counters and failure stream start complete.
    redis.call('HSET', rkey(run, 'tally'), 'counted', '1', 'failures_kept', '1')
  end
  redis.call('ZADD', rkey(run, 'jobs'), 0, id)
  redis.call('HINCRBY', rkey(run, 'counts'), 'total', 1)
  move(id, run, group, false, state)
  if state == 'queued' then
    redis.call('HSET', k, 'queued_at', NOW)
  end
  event(run, id, 'planned', {'to', state, 'previous', f['previous'] or ''})
  return true
end
